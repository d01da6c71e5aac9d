"""A whole scenario: the plant, both controllers and the run, as :mod:`virtual_cavity.sim.config`
builds it from the files in ``config/`` (validated once, at the edge: code may trust it)."""
from __future__ import annotations

from dataclasses import dataclass, field

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity.model.params import PlantParams


@dataclass
class RunParams:
    """A run: seed, duration, metrics window and the instability checks.

    Attributes
    ----------
    seed : int
        Seed of the microphonics (and of everything random in a run).
    duration_s : float
        Default duration of `vcav run` [s].
    settle_s : float
        Settling window excluded from the steady-state metrics [s].
    divergence_field_factor : float
        Divergence bound [1]: abs(V) above this many times the set point, or abs(detuning) above
        divergence_detuning_hz, stops the run as unstable.
    divergence_detuning_hz : float
        Divergence bound on abs(detuning) [Hz].
    saturation_limit_s : float
        The piezo command at its voltage limits on more than this much time [s] within the last 3 x
        this (a sliding window) is reported as unstable, a limit cycle (0 = off).
    saturation_fraction : float
        A completed run whose piezo command is on a voltage rail, or whose amplifier is
        compressed beyond compression_limit_db, on more than this fraction of the metrics
        window [1] is ``saturated`` (:mod:`virtual_cavity.sim.verdict`).
    compression_limit_db : float
        Gain compression of the amplifier [dB] counted as "in compression".
    limit_cycle_factor : float
        A completed run whose detuning RMS is more than this many times the open-loop twin's
        [1] is ``limit_cycle``.
    unanswered_fraction : float
        A real-time run that left more than this fraction of the tuner's samples unanswered
        [1] is ``degraded``.
    """
    seed: int = 1
    duration_s: float = 1.0
    settle_s: float = 0.3
    divergence_field_factor: float = 3.0
    divergence_detuning_hz: float = 1.0e5
    saturation_limit_s: float = 0.02
    saturation_fraction: float = 0.05
    compression_limit_db: float = 1.0
    limit_cycle_factor: float = 3.0
    unanswered_fraction: float = 0.05


@dataclass
class Scenario:
    """A complete scenario: the plant, both controllers and the run.

    Attributes
    ----------
    name : str
        Name of the scenario.
    description : str
        One line about it.
    plant : PlantParams
        The plant.
    llrf : LlrfParams
        The RF field controller.
    tuner : TunerParams
        The tuner controller.
    run : RunParams
        The run.
    sources : list[str]
        The files this scenario was read from (provenance).
    """
    name: str = 'custom'
    description: str = ''
    plant: PlantParams = field(default_factory=PlantParams)
    llrf: LlrfParams = field(default_factory=LlrfParams)
    tuner: TunerParams = field(default_factory=TunerParams)
    run: RunParams = field(default_factory=RunParams)
    sources: list[str] = field(default_factory=list)
