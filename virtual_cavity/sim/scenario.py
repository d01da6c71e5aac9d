"""A whole scenario: the plant, both controllers and the run, as :mod:`virtual_cavity.sim.config`
builds it from the files in ``config/`` (validated once, at the edge: code may trust it)."""
from __future__ import annotations

from dataclasses import dataclass, field

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity.model.params import PlantParams
from virtual_cavity.paramspec import param

#: the largest seed (numpy's SeedSequence takes any non-negative integer; a ROS 2 integer
#: parameter holds this)
SEED_MAX = 2 ** 32 - 1


@dataclass
class RunParams:
    """A run: seed, duration, metrics window and the instability checks.

    Attributes
    ----------
    seed : int
        Seed of the microphonics and of the receivers' noise (of everything random in a run).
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
    seed: int = param(1, '-', 0, SEED_MAX, "seed of the microphonics and of the "
                    "receivers' noise")
    duration_s: float = param(1.0, 's', 1e-6, 1e6, 'simulated duration of the run (at least one '
                              'sample)')
    settle_s: float = param(0.3, 's', 0.0, 1e6, 'start of the metrics window')
    divergence_field_factor: float = param(3.0, '1', 1.01, 1e3, '|V| above this x the set point '
                                           'stops the run as unstable')
    divergence_detuning_hz: float = param(1.0e5, 'Hz', 1.0, 1e7, '|detuning| above this stops '
                                          'the run as unstable')
    saturation_limit_s: float = param(0.02, 's', 0.0, 1e3, 'piezo at its limits for longer (in 3 '
                                      'x this) is unstable (0 = off)')
    saturation_fraction: float = param(0.05, '1', 0.0, 1.0, 'piezo on a rail or amplifier in '
                                       'compression on more of the window: saturated')
    compression_limit_db: float = param(1.0, 'dB', 0.01, 20.0, 'amplifier gain compression '
                                        'counted as in compression')
    limit_cycle_factor: float = param(3.0, '1', 1.0, 1e3, 'detuning RMS above this x the '
                                      'open-loop twin: limit_cycle')
    unanswered_fraction: float = param(0.05, '1', 0.0, 1.0, 'tuner samples left unanswered '
                                       'above this (real time): degraded')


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
    name: str = param('custom', '-', text='scenario name')
    description: str = param('', '-', text='scenario description')
    plant: PlantParams = field(default_factory=PlantParams)
    llrf: LlrfParams = field(default_factory=LlrfParams)
    tuner: TunerParams = field(default_factory=TunerParams)
    run: RunParams = field(default_factory=RunParams)
    sources: list[str] = field(default_factory=list)
