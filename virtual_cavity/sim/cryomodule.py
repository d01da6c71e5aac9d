"""A cryomodule: ``n_cavities`` cavities around one scenario, each with its own seeded spread of
QL, pre-tune offset and mechanical mode frequencies, a beam phase of its own, and the cryostat's
shared vibration coupled into every cavity's detuning with a weight of its own.

The file (``config/cryomodule.yaml``) is a scenario file (the base: plant, controllers, run, read
on top of ``config/plant.yaml`` as any scenario) with one more mapping, ``/**.cryomodule``
(:class:`CryomoduleParams`).  :func:`load_cryomodule` reads it; :func:`cavity_scenarios` turns it
into one single-cavity :class:`~virtual_cavity.sim.scenario.Scenario` per cavity (a pure
function: cavity i's parameters and seed by the rules below), so that "a single-cavity run with
that cavity's parameters" is ``run_inprocess(cavity_scenarios(cm)[i])``.

Rules (docs/cryomodule.md says why):

- cavity i's seed (its own microphonics and receiver noise) is the first 32-bit word of
  ``numpy.random.SeedSequence([run.seed, 28, 1, i])``;
- its spread draws come from ``numpy.random.default_rng([run.seed, 28, 0, i])``, in this order:
  u_QL, u_offset, then one u per mechanical mode, each uniform in [-1, 1): QL = QL0 (1 +
  ql_rel_spread u_QL), detuning offset = offset0 + pretune_offset_spread_hz u_offset, omega_n[j]
  = omega_n0[j] (1 + mode_frequency_rel_spread u_j).  A cavity's draws depend on the run seed
  and i only (not on n_cavities: cavity 3 is the same in a module of 4 and of 64);
- the shared disturbance's unit normals: ``NormalStream([run.seed, 28, 2])``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from virtual_cavity import paramspec as PS
from virtual_cavity.model.params import MicrophonicsParams, PlantParams
from virtual_cavity.paramspec import param, when
from virtual_cavity.sim import config as C
from virtual_cavity.sim.scenario import Scenario

#: the tag of this feature in the seed sequences (issue 28)
SEED_TAG = 28
#: the seed streams under the tag: the spreads, the cavities' own seeds, the shared disturbance
STREAM_SPREAD, STREAM_CAVITY, STREAM_SHARED = 0, 1, 2
#: the most cavities of one run
MAX_CAVITIES = 256
#: the settings of docs/cryomodule.md's vector_sum examples (``--set`` keys): the pulsed
#: machines' QL (European XFEL's 4.6e6), no motor pre-tune, the piezo loop from the start,
#: no adaptive feedforward ("Two topologies": at the file's QL the sum does not settle)
VECTOR_SUM_SETTINGS = {'cryomodule.topology': 'vector_sum', 'electrical.ql': 4.6e6,
                       'electrical.pretune_field_v': 0.0, 'tuner_node.enable_s': 0.0,
                       'tuner_node.feedforward': 'none'}
#: the same for the real-time module (the file's feedforward kept) at 4.5 MV ("The vector sum
#: in real time": at the file's 9 MV its 1 kHz tuners do not hold the cavities)
VECTOR_SUM_REALTIME_SETTINGS = {'cryomodule.topology': 'vector_sum', 'electrical.ql': 4.6e6,
                                'electrical.pretune_field_v': 0.0, 'tuner_node.enable_s': 0.0,
                                'llrf_node.setpoint_v': 4.5e6}


@dataclass
class CryomoduleParams:
    """The cavities of a cryomodule around one scenario (``/**.cryomodule``).

    Attributes
    ----------
    n_cavities : int
        Cavities [1].
    topology : str
        'per_cavity': one amplifier and one LLRF loop per cavity (CW, LCLS-II);
        'vector_sum': one amplifier and one LLRF loop on the vector sum, the drive split to the
        cavities with fixed phases (pulsed XFEL / FLASH).  A tuner loop per cavity in both.
    ql_rel_spread : float
        Half width of the uniform relative spread of QL [1].
    pretune_offset_spread_hz : float
        Half width of the uniform spread of the static detuning left by the motor tuner [Hz].
    mode_frequency_rel_spread : float
        Half width of the uniform relative spread of each mechanical mode frequency [1].
    beam_phase_deg : list of float
        Each cavity's beam phase [deg] (empty: every cavity the base's ``beam.phase_deg``).
    drive_split_phase_deg : list of float
        vector_sum: the phase of the drive split to each cavity [deg] (empty: all 0).
    shared_source : str
        'model': the shared disturbance is the seeded modal part and line below; 'bag': the
        microphonics part of a recorded run (``shared_bag_path``) replayed, sample by sample.
    shared_bag_path : str
        The recording replayed as the shared disturbance at weight 1 (shared_source 'bag').
    shared_rms_hz : float
        RMS of the shared vibration's modal part at weight 1 [Hz] (0 = none).
    shared_line_hz, shared_line_amplitude_hz, shared_line_phase_deg : float
        A shared line [Hz], its amplitude at weight 1 [Hz] (0 = none) and phase [deg].
    shared_weights : list of float
        Each cavity's weight of the shared disturbance [1] (empty: the default pattern
        1 - 0.5 i / (n - 1), 1 for a single cavity).
    microphonics_bag_paths : list of str
        Cavity i's own microphonics replayed from the recording ``microphonics_bag_paths[i]``
        (a single cavity's ``microphonics.source: bag``); '' keeps cavity i's seeded model;
        empty: every cavity its model.
    """
    n_cavities: int = param(8, '1', 1, MAX_CAVITIES, 'cavities of the cryomodule')
    topology: Literal['per_cavity', 'vector_sum'] = param(
        'per_cavity', '-', text="'per_cavity' (an amplifier and an LLRF loop each) or "
        "'vector_sum' (one of each on the vector sum)")
    ql_rel_spread: float = param(0.1, '1', 0.0, 0.5, 'half width of the uniform relative '
                                 'spread of QL')
    pretune_offset_spread_hz: float = param(10.0, 'Hz', 0.0, 1e4, 'half width of the uniform '
                                            'spread of the static detuning')
    mode_frequency_rel_spread: float = param(0.02, '1', 0.0, 0.2, 'half width of the uniform '
                                             'relative spread of each mode frequency')
    beam_phase_deg: list[float] = param(list, 'deg', -360.0, 360.0, "each cavity's beam phase "
                                        "(empty: the base's beam.phase_deg)")
    drive_split_phase_deg: list[float] = param(list, 'deg', -360.0, 360.0, 'phase of the drive '
                                               'split to each cavity (empty: 0)',
                                               used=when(topology='vector_sum'))
    shared_source: Literal['model', 'bag'] = param(
        'model', '-', text="the shared disturbance: 'model' (the seeded modes and line) or "
        "'bag' (a recording replayed)")
    shared_bag_path: str = param('', '-', text="recording replayed as the shared disturbance "
                                 "(its microphonics_hz, at weight 1)",
                                 used=when(shared_source='bag'))
    shared_rms_hz: float = param(1.0, 'Hz', 0.0, 1e3, 'RMS of the shared vibration at weight 1 '
                                 '(0 = none)', used=when(shared_source='model'))
    shared_line_hz: float = param(30.0, 'Hz', 0.0, 1e4, 'frequency of the shared line',
                                  used=when(shared_source='model'))
    shared_line_amplitude_hz: float = param(0.0, 'Hz', 0.0, 1e3, 'amplitude of the shared line '
                                            'at weight 1 (0 = none)',
                                            used=when(shared_source='model'))
    shared_line_phase_deg: float = param(0.0, 'deg', -360.0, 360.0, 'phase of the shared line',
                                         used=when(shared_source='model'))
    shared_weights: list[float] = param(list, '1', 0.0, 10.0, "each cavity's weight of the "
                                        'shared disturbance (empty: 1 - 0.5 i / (n - 1))')
    microphonics_bag_paths: list[str] = param(list, '-', text="each cavity's own microphonics "
                                              "replayed from a recording ('': its seeded model; "
                                              'empty: every cavity its model)')


@dataclass
class CryomoduleScenario:
    """A cryomodule run: the base scenario and the cryomodule section.

    Attributes
    ----------
    base : Scenario
        The single-cavity scenario every cavity starts from.
    cm : CryomoduleParams
        The cryomodule.
    """
    base: Scenario
    cm: CryomoduleParams

    @property
    def name(self) -> str:
        """The scenario's name."""
        return self.base.name

    @property
    def n(self) -> int:
        """Cavities."""
        return self.cm.n_cavities


# --------------------------------------------------------------------------------------------
# the rules


def cavity_seed(run_seed: int, i: int) -> int:
    """Cavity i's seed: the first 32-bit word of SeedSequence([run_seed, 28, 1, i])."""
    ss = np.random.SeedSequence([int(run_seed), SEED_TAG, STREAM_CAVITY, int(i)])
    return int(ss.generate_state(1, np.uint32)[0])


def spread_draws(run_seed: int, i: int, n_modes: int) -> np.ndarray:
    """Cavity i's 2 + n_modes uniform draws in [-1, 1): u_QL, u_offset, u_mode[0..]."""
    rng = np.random.default_rng([int(run_seed), SEED_TAG, STREAM_SPREAD, int(i)])
    return rng.uniform(-1.0, 1.0, 2 + n_modes)


def shared_seed(run_seed: int) -> list[int]:
    """The seed of the shared disturbance's unit normals (a NormalStream seed)."""
    return [int(run_seed), SEED_TAG, STREAM_SHARED]


def weights(cm: CryomoduleParams) -> np.ndarray:
    """The shared disturbance's weight of each cavity [1]: ``shared_weights``, or the default
    pattern 1 - 0.5 i / (n - 1) (1 at cavity 0, the end nearest the assumed source, 0.5 at the
    far end; 1 for a single cavity)."""
    n = cm.n_cavities
    if cm.shared_weights:
        return np.asarray(cm.shared_weights, float)
    if n == 1:
        return np.ones(1)
    return 1.0 - 0.5 * np.arange(n) / (n - 1)


def shared_on(cm: CryomoduleParams) -> bool:
    """The shared disturbance reaches a cavity (a non-zero part, or a replayed recording, and
    a non-zero weight)."""
    part = (cm.shared_source == 'bag' or cm.shared_rms_hz > 0
            or cm.shared_line_amplitude_hz > 0)
    return bool(part and np.any(weights(cm) != 0.0))


def split_phases_rad(cm: CryomoduleParams) -> np.ndarray:
    """The phase of the drive split to each cavity [rad] (vector_sum; 0 without a list)."""
    if cm.drive_split_phase_deg:
        return np.radians(np.asarray(cm.drive_split_phase_deg, float))
    return np.zeros(cm.n_cavities)


def calibration(cms: CryomoduleScenario) -> np.ndarray:
    """The vector sum's coefficients c_i = exp(-j phi_i) / N [1], phi_i the phase cavity i's
    field is meant to have: the set point phase, plus the split phase with the vector_sum
    topology.  VS = sum_i c_i V_i (cavity order): each cavity's set point adds in phase and the
    vector sum's set point is the set point of one cavity."""
    phi = math.radians(cms.base.llrf.setpoint_phase_deg) + (
        split_phases_rad(cms.cm) if cms.cm.topology == 'vector_sum' else 0.0)
    return np.exp(-1j * (phi + np.zeros(cms.n))) / cms.n


def cavity_scenarios(cms: CryomoduleScenario) -> list[Scenario]:
    """One single-cavity scenario per cavity (module docstring: the seed and spread rules).

    With the vector_sum topology each cavity's amplifier is ideal (the one amplifier of the
    module is the base's, in the compiled block).  Each scenario is validated; a drawn QL that
    is not below Q0 is an error naming the cavity."""
    base, cm = cms.base, cms.cm
    p = base.plant
    n_modes = len(p.mechanics.omega_n_rad_s)
    out = []
    for i in range(cm.n_cavities):
        u = spread_draws(base.run.seed, i, n_modes)
        # Python floats (the same float64 bits): a scenario is written as a parameter file
        e = dataclasses.replace(p.electrical,
                                ql=float(p.electrical.ql * (1.0 + cm.ql_rel_spread * u[0])),
                                detuning_offset_hz=float(p.electrical.detuning_offset_hz
                                                         + cm.pretune_offset_spread_hz * u[1]))
        omega = [float(w * (1.0 + cm.mode_frequency_rel_spread * x))
                 for w, x in zip(p.mechanics.omega_n_rad_s, u[2:])]
        mech = dataclasses.replace(p.mechanics, omega_n_rad_s=omega)
        beam = p.beam if not cm.beam_phase_deg else dataclasses.replace(
            p.beam, phase_deg=float(cm.beam_phase_deg[i]))
        amp = p.amplifier if cm.topology == 'per_cavity' else dataclasses.replace(
            p.amplifier, bandwidth_hz=0.0, saturation_power_w=0.0, saturation=0.0,
            latency_samples=0)
        plant = dataclasses.replace(p, electrical=e, mechanics=mech, beam=beam, amplifier=amp,
                                    microphonics=cavity_microphonics(cms, i))
        run = dataclasses.replace(base.run, seed=cavity_seed(base.run.seed, i))
        sc = dataclasses.replace(base, plant=plant, run=run, name=f'{base.name} cavity {i}')
        C.validate(sc, f'{base.sources[-1] if base.sources else base.name} (cavity {i})')
        out.append(sc)
    return out


def cavity_microphonics(cms: CryomoduleScenario, i: int) -> MicrophonicsParams:
    """Cavity i's own microphonics: the base's, or with ``microphonics_bag_paths[i]`` the
    single cavity's replay of that recording (``source: bag``, enabled)."""
    mic = cms.base.plant.microphonics
    paths = cms.cm.microphonics_bag_paths
    if not paths or not paths[i]:
        return mic
    return dataclasses.replace(mic, enabled=True, source='bag', bag_path=paths[i])


def shared_plant(cms: CryomoduleScenario) -> PlantParams:
    """The plant whose microphonics is the shared disturbance: the base's modes (nominal
    frequencies, the base's microphonics weights) driven by the shared RMS, and the shared
    line; with ``shared_source`` 'bag' the replay of ``shared_bag_path`` instead (the single
    cavity's ``source: bag``: no modal part, no line)."""
    cm = cms.cm
    if cm.shared_source == 'bag':
        mic = MicrophonicsParams(enabled=True, source='bag', rms_hz=0.0,
                                 line_amplitude_hz=0.0, bag_path=cm.shared_bag_path)
    else:
        mic = MicrophonicsParams(enabled=True, source='model', rms_hz=cm.shared_rms_hz,
                                 line_hz=cm.shared_line_hz,
                                 line_amplitude_hz=cm.shared_line_amplitude_hz,
                                 line_phase_deg=cm.shared_line_phase_deg)
    return dataclasses.replace(cms.base.plant, microphonics=mic)


def recordings(cm: CryomoduleParams) -> list[tuple[str, str]]:
    """The recordings a run replays, as (key, path): the shared one
    (``/**.cryomodule.shared_bag_path``), then each cavity's
    (``/**.cryomodule.microphonics_bag_paths[i]``)."""
    out = []
    if cm.shared_source == 'bag':
        out.append((f'/**.{SECTION}.shared_bag_path', cm.shared_bag_path))
    out += [(f'/**.{SECTION}.microphonics_bag_paths[{i}]', path)
            for i, path in enumerate(cm.microphonics_bag_paths) if path]
    return out


# --------------------------------------------------------------------------------------------
# the file


SECTION = 'cryomodule'


def is_cryomodule_file(scenario) -> bool:
    """Does the scenario file (as ``vcav run`` names it) hold a ``/**.cryomodule`` section?"""
    try:
        return SECTION in C.read_param_file(C.scenario_path(scenario)).get('/**', {})
    except C.ConfigError:
        return False        # the single-cavity loader says what is wrong with it


def load_cryomodule(scenario, overrides=None, *, labels=None, warn=None,
                    strict: bool = False) -> CryomoduleScenario:
    """Load a cryomodule file: the base scenario (:func:`virtual_cavity.sim.config.load_scenario`
    of the file without its cryomodule section) and the section, with ``overrides`` (keys
    ``cryomodule.NAME`` go to the section, the others to the base); validated (a
    :class:`~virtual_cavity.sim.config.ConfigError` names the file or option and the key)."""
    path = C.scenario_path(scenario)
    src = str(path)
    sections = C.read_param_file(path)
    section = dict(sections.get('/**', {})).get(SECTION)
    if section is None:
        raise C.ConfigError(src, f'/**.{SECTION}', 'missing: not a cryomodule file')
    if not isinstance(section, dict):
        raise C.ConfigError(src, f'/**.{SECTION}', 'expected a mapping of ' + ', '.join(
            f.name for f in dataclasses.fields(CryomoduleParams)))
    cm = C.build(CryomoduleParams, section, src, f'/**.{SECTION}')
    base_over, labels = {}, dict(labels or {})
    for k, v in (overrides or {}).items():
        full = C.full_key(k)
        if full.startswith(f'/**.{SECTION}.'):
            name = full[len(f'/**.{SECTION}.'):]
            cm = C._update(cm, {name: v}, labels.get(k, '<overrides>'), f'/**.{SECTION}')
        else:
            base_over[k] = v
    base = C.load_scenario(path, base_over or None, labels=labels, warn=warn, strict=strict,
                           skip_sections=(SECTION,))
    cms = CryomoduleScenario(base, cm)
    validate(cms, src)
    return _absolute_recordings(cms)


def _absolute_recordings(cms: CryomoduleScenario) -> CryomoduleScenario:
    """The recordings' paths made absolute (the resolved file is every cavity node's and a
    cavity recording's provenance: read from another directory, it must find them)."""
    cm = cms.cm
    shared = str(Path(cm.shared_bag_path).resolve()) if cm.shared_bag_path else ''
    own = [str(Path(p).resolve()) if p else '' for p in cm.microphonics_bag_paths]
    return dataclasses.replace(cms, cm=dataclasses.replace(
        cm, shared_bag_path=shared, microphonics_bag_paths=own))


def validate(cms: CryomoduleScenario, src: str) -> None:
    """The conditions between values: the lists of one value per cavity, the bag replay and
    the topology's needs."""
    cm = cms.cm
    for name in ('beam_phase_deg', 'drive_split_phase_deg', 'shared_weights',
                 'microphonics_bag_paths'):
        v = getattr(cm, name)
        if v and len(v) != cm.n_cavities:
            raise C.ConfigError(src, f'/**.{SECTION}.{name}', f'expected {cm.n_cavities} values '
                                f'(n_cavities) or none, got {len(v)}')
    mic = cms.base.plant.microphonics
    if mic.enabled and mic.source == 'bag':
        raise C.ConfigError(src, '/**.microphonics.source', "'bag' would replay one recording "
                            "as every cavity's own microphonics: give "
                            f'{SECTION}.shared_source: bag and {SECTION}.shared_bag_path (the '
                            f'shared disturbance) or {SECTION}.microphonics_bag_paths (one per '
                            'cavity)')
    if cm.shared_source == 'bag' and not cm.shared_bag_path:
        raise C.ConfigError(src, f'/**.{SECTION}.shared_bag_path',
                            "needed when cryomodule.shared_source is 'bag'")
    for key, path in recordings(cm):
        if not Path(path).exists():
            raise C.ConfigError(src, key, f'no such bag: {path}')
    for key, obj, f in [(f'/**.{SECTION}.{n}', cm, f) for n, _o, f in PS.walk(CryomoduleParams)]:
        C.check_value(src, key, getattr(obj, f.name), f.metadata.get(PS.KEY),
                      PS.type_hints(CryomoduleParams)[f.name])


def cryomodule_sections(cms: CryomoduleScenario) -> dict:
    """The resolved file (every value explicit): the base's sections with the cryomodule
    mapping under ``/**`` (``params.yaml`` of a run)."""
    secs = C.to_sections(cms.base)
    secs['/**']['ros__parameters'][SECTION] = dataclasses.asdict(cms.cm)
    return secs


def _params_comment(cms: CryomoduleScenario) -> str:
    return f'resolved cryomodule {cms.name!r} from: {", ".join(cms.base.sources)}'


def write_params_file(cms: CryomoduleScenario, path) -> Path:
    """Write the resolved cryomodule file (:func:`cryomodule_sections`)."""
    return C.write_sections(path, _params_comment(cms), cryomodule_sections(cms))


def params_text(cms: CryomoduleScenario) -> str:
    """The text of :func:`write_params_file` (a cavity's recording holds it in its
    provenance)."""
    return C.sections_text(_params_comment(cms), cryomodule_sections(cms))
