"""What the cryomodule over ROS 2 needs without ROS: the cavity files, the shared disturbance
injected step by step, and the module's result from its cavities' series.

Over ROS 2 (docs/cryomodule.md "Over ROS 2") every cavity speaks the single-cavity topic
contract in a namespace of its own (``/cm1/cav<i>``: :func:`virtual_cavity.lockstep.topics.cavity_namespace`),
its controllers are the ordinary ``llrf_node`` and ``tuner_node`` started in that namespace, and
one process, the cryomodule node, is the time master of every cavity: a cavity node per cavity
(:class:`virtual_cavity.ros.cavity_master.CavityNode`, its own rclpy node in the namespace),
stepped together by :func:`virtual_cavity.lockstep.master.run_together`.

- :func:`cavity_sections` / :func:`write_cavity_file`: cavity i's parameter file, ``cav<i>.yaml``:
  ``/**`` its scenario (:func:`virtual_cavity.sim.cryomodule.cavity_scenarios`), and the
  sections of its cavity node and controllers under their names in the namespace
  (``/cm1/cav3/llrf_node``; a bare ``llrf_node`` matches only the root namespace's node);
- :class:`SharedInjection`: the shared disturbance of the run, computed as the in-process engine
  computes it (:class:`virtual_cavity.sim.cryomodule_shared.SharedDisturbance`), put into cavity c's
  static offset before the RF half of step k as ``offset0 + w_c x shared[k + 1]``: the value and
  the place of the compiled block loop's injection (run_packed), so the series are the same bits;
- :class:`VectorSumLoop` (the vector_sum topology): the vector sum of step k from the cavities'
  samples, the module's one amplifier on the vector-sum controller's drive and the drive split
  to each cavity, with the compiled block's arithmetic in its order;
  :func:`vector_sum_sections` / :func:`write_vector_sum_file`: the file of the vector-sum
  controller's namespace (``/cm1/vector_sum``);
- :func:`assemble`: the :class:`~virtual_cavity.sim.cryomodule_engine.CryomoduleResult` of the
  cavities' series (the vector sum in cavity order, as in-process).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import yaml

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import config as C
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.model.amplifier import amplifier_push
from virtual_cavity.sim.cmblock import AF_ALPHA, AF_RAPP, AF_SAT, AI_HEAD, AI_LAT, AS_FIFO
from virtual_cavity.sim.cryomodule_engine import CryomoduleResult, vector_sum_parts
from virtual_cavity.sim.cryomodule_recording import vector_sum_scenario
from virtual_cavity.sim.cryomodule_shared import SharedInjection
from virtual_cavity.sim.cryomodule_series import vector_sum
from virtual_cavity.sim.result import RunResult
from virtual_cavity.sim.series import Series

#: the name of cavity i's parameter file in the run's directory
CAVITY_FILE = 'cav{i}.yaml'
#: the vector-sum controller's namespace in the module's, its parameter file, its time
#: master's node name and the file of its arrays (in its out_dir)
VECTOR_SUM_NS = 'vector_sum'
VECTOR_SUM_FILE = 'vector_sum.yaml'
VECTOR_SUM_NODE = 'vector_sum_node'
VECTOR_SUM_SERIES = 'vector_sum.npz'


def vector_sum_namespace(module: str = T.MODULE_NAMESPACE) -> str:
    """The namespace of the vector-sum controller of the module namespace ``module``
    (``/cm1/vector_sum``)."""
    return '/' + module.strip('/') + '/' + VECTOR_SUM_NS


def cavity_file(directory, i: int) -> Path:
    """Cavity i's parameter file in ``directory``."""
    return Path(directory) / CAVITY_FILE.format(i=int(i))


def cavity_sections(sc, ns: str, cavity_params: dict, controller_params: dict) -> dict:
    """Cavity ``sc``'s parameter file in namespace ``ns`` (a mapping): ``/**`` its scenario,
    ``<ns>/cavity_node`` (``cavity_params``: the cavity node's runtime parameters),
    ``<ns>/llrf_node`` and ``<ns>/tuner_node`` (the controllers' sections and
    ``controller_params``)."""
    secs = _plain(C.to_sections(sc))
    out = {'/**': secs['/**'],
           f'{ns}/cavity_node': {'ros__parameters': dict(cavity_params)}}
    for node in ('llrf_node', 'tuner_node'):
        prm = dict(secs[node]['ros__parameters'])
        prm.update(controller_params)
        out[f'{ns}/{node}'] = {'ros__parameters': prm}
    return out


def _plain(d):
    """``d`` with numpy scalars as Python numbers (the drawn spreads are numpy floats; YAML
    writes Python's, the same float64 bits)."""
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d.item() if isinstance(d, np.generic) else d


def write_cavity_file(path, sc, ns: str, cavity_params: dict,
                      controller_params: dict) -> Path:
    """Write :func:`cavity_sections` to ``path``."""
    return C.write_sections(path, f'{sc.name!r} in {ns} (a cryomodule over ROS 2)',
                            cavity_sections(sc, ns, cavity_params, controller_params))


def vector_sum_sections(cms: CM.CryomoduleScenario, ns: str, master_params: dict,
                        controller_params: dict) -> dict:
    """The vector-sum namespace's parameter file (a mapping): ``/**`` the controller's scenario
    (:func:`vector_sum_scenario`), ``<ns>/vector_sum_node`` (``master_params``: its time
    master's runtime parameters, those of a cavity node) and ``<ns>/llrf_node``."""
    secs = _plain(C.to_sections(vector_sum_scenario(cms)))
    prm = dict(secs['llrf_node']['ros__parameters'])
    prm.update(controller_params)
    return {'/**': secs['/**'],
            f'{ns}/{VECTOR_SUM_NODE}': {'ros__parameters': dict(master_params)},
            f'{ns}/llrf_node': {'ros__parameters': prm}}


def write_vector_sum_file(path, cms: CM.CryomoduleScenario, ns: str, master_params: dict,
                          controller_params: dict) -> Path:
    """Write :func:`vector_sum_sections` to ``path``."""
    return C.write_sections(path, f'the vector-sum controller of {cms.name!r} in {ns}',
                            vector_sum_sections(cms, ns, master_params, controller_params))


class VectorSumLoop:
    """The vector_sum topology's part of the time master, without ROS: the arithmetic of the
    compiled block (``sim/cmblock.vector_sum_block``) in its order, so that the cavities get the
    same bits.

    At step k, once every cavity's sample of step k is taken, :meth:`sum` gives VS = sum_c
    cal[c] probe_measured[c], added from 0j in cavity order (and the true VS likewise): the
    vector-sum controller's probe.  With the controller's drive d of step k, :meth:`amplify`
    pushes it through the module's one amplifier (``amplifier_push``, the base's amplifier: the
    same state, FIFO and parameters as in-process) and returns each cavity's drive split[c] x u.

    Attributes ``probe``, ``probe_measured``, ``drive`` (n,): the true VS, the measured VS [V]
    and the controller's drive [drive units] of each step (NaN until given); they are the
    fields of ``ser``, a run's series (its other fields unused), which the vector-sum bag
    records (:data:`virtual_cavity.sim.cryomodule_recording.VECTOR_SUM_TOPICS`).
    """

    def __init__(self, cms: CM.CryomoduleScenario, n: int):
        _llrf, (self.af, self.ai, self.a_s), self.split = vector_sum_parts(cms)
        self.cal = CM.calibration(cms)
        self.ser = Series.empty(n, cms.base.plant.ts_s)
        d = self.ser.data
        d['t_s'][:] = np.arange(n) * cms.base.plant.ts_s
        self.probe, self.probe_measured, self.drive = d['probe'], d['probe_measured'], d['drive']
        self.drive[:] = complex(math.nan, math.nan)

    def sum(self, k: int, probes, measured) -> complex:
        """The measured VS of step k from the cavities' true and measured probes (cavity
        order); both sums kept in the arrays."""
        vs_m = 0j
        vs_t = 0j
        for c, cal in enumerate(self.cal):
            vs_m += cal * measured[c]
            vs_t += cal * probes[c]
        self.probe[k] = vs_t
        self.probe_measured[k] = vs_m
        return complex(vs_m)

    def amplify(self, k: int, drive: complex) -> list[complex]:
        """Each cavity's drive of step k [drive units] from the controller's ``drive``."""
        self.drive[k] = drive
        af, ai = self.af, self.ai
        u_re, u_im, ai[AI_HEAD] = amplifier_push(self.a_s, AS_FIFO, ai[AI_LAT], ai[AI_HEAD], 0,
                                                 af[AF_ALPHA], af[AF_SAT], af[AF_RAPP],
                                                 drive.real, drive.imag)
        u = complex(u_re, u_im)
        return [s * u for s in self.split]

    def save(self, path, k: int) -> None:
        """The arrays of the first ``k`` steps into ``path`` (npz)."""
        np.savez(path, probe=self.probe[:k], probe_measured=self.probe_measured[:k],
                 drive=self.drive[:k])


def namespaces(n: int, module: str = T.MODULE_NAMESPACE) -> list[str]:
    """The namespaces of ``n`` cavities of the module namespace ``module``."""
    return [T.cavity_namespace(i, module) for i in range(n)]


@dataclasses.dataclass(frozen=True)
class Served:
    """One controller of a cryomodule over ROS 2: its ``label`` (``cav3.tuner``,
    ``vector_sum.llrf``: the names of ``--external``), ``role`` ('llrf' / 'tuner'), namespace
    ``ns`` and the parameter file ``path`` it takes its parameters from."""
    label: str
    role: str
    ns: str
    path: Path


def controller_label(cavity: int, role: str) -> str:
    """The name of cavity ``cavity``'s ``role`` controller (``cav3.tuner``; cavity -1: the
    vector-sum controller, ``vector_sum.llrf``)."""
    return f'{VECTOR_SUM_NS}.{role}' if cavity < 0 else f'cav{int(cavity)}.{role}'


def awaited_roles(path: Path, section: str) -> list[str]:
    """The roles the time master of ``path`` awaits (its section ``section``'s ``controllers``,
    the cavity node's default ['llrf', 'tuner'] when not given); ValueError naming the file
    when it has no such section."""
    try:
        doc = yaml.safe_load(Path(path).read_text()) or {}
        prm = doc[section]['ros__parameters']
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise ValueError(f'{path}: no section {section!r} with ros__parameters ({e})') from None
    roles = prm.get('controllers', ['llrf', 'tuner'])
    roles = [roles] if isinstance(roles, str) else list(roles)
    return [r for r in roles if r != 'none']


def served_controllers(files_dir, n: int, module: str = T.MODULE_NAMESPACE,
                       vector_sum: bool = False, external=()) -> list[Served]:
    """Every controller of a cryomodule of ``n`` cavities whose files are in ``files_dir``
    (the run's ``cav<i>.yaml``, and ``vector_sum.yaml`` with ``vector_sum``), in the order
    vector sum, then cavity 0's llrf, tuner, cavity 1's ...: those each time master awaits
    (its file's ``controllers``) but the ``external`` labels (:func:`controller_label`).
    ValueError for an external label that is no controller of the module, or a missing file."""
    out = []
    if vector_sum:
        ns = vector_sum_namespace(module)
        f = Path(files_dir) / VECTOR_SUM_FILE
        out += [Served(controller_label(-1, r), r, ns, f)
                for r in awaited_roles(f, f'{ns}/{VECTOR_SUM_NODE}')]
    for i, ns in enumerate(namespaces(n, module)):
        f = cavity_file(files_dir, i)
        out += [Served(controller_label(i, r), r, ns, f)
                for r in ('llrf', 'tuner') if r in awaited_roles(f, f'{ns}/cavity_node')]
    labels = [s.label for s in out]
    unknown = sorted(set(external) - set(labels))
    if unknown:
        raise ValueError(f'external {unknown[0]!r}: not a controller of this cryomodule (its '
                         f'controllers: {", ".join(labels)})')
    return [s for s in out if s.label not in set(external)]


def assemble(cms: CM.CryomoduleScenario, cavities: list[RunResult],
             shared: SharedInjection, engine: str = 'distributed',
             vs_arrays: dict | None = None) -> CryomoduleResult:
    """The module's result from its cavities' results: every series cut at the shortest (a
    cavity that stopped ends the others), the vector sum in cavity order, the shared
    disturbance and the status of the first cavity that did not complete.  ``vs_arrays``
    (the vector_sum topology): the vector-sum loop's ``probe``, ``probe_measured`` and
    ``drive`` (:meth:`VectorSumLoop.save`), cut there too."""
    k = min(len(r.series) for r in cavities)
    if vs_arrays is not None:
        k = min(k, len(vs_arrays['drive']))
    cut = [r if len(r.series) == k else _truncated(r, k) for r in cavities]
    cal = CM.calibration(cms)
    ts = cms.base.plant.ts_s
    vsum = {'t_s': np.arange(k) * ts,
            'probe': vector_sum([r.series.probe for r in cut], cal),
            'probe_measured': vector_sum([r.series.probe_measured for r in cut], cal),
            'drive': np.full(k, complex(np.nan, np.nan)), 'calibration': cal}
    if vs_arrays is not None:
        vsum.update({key: np.asarray(vs_arrays[key])[:k]
                     for key in ('probe', 'probe_measured', 'drive')})
    bad = [(c, r) for c, r in enumerate(cut) if r.status != 'completed']
    status, reason, stopped = 'completed', '', None
    if bad:
        c, r = next(((c, r) for c, r in bad if r.status != 'interrupted'), bad[0])
        status, reason, stopped = r.status, f'cavity {c}: {r.reason}', r.stopped_at_s
    return CryomoduleResult(cms, cut, vsum, shared.shared_hz[:k], shared.weights, status,
                            reason, stopped, engine=engine)


def _truncated(r: RunResult, k: int) -> RunResult:
    """``r`` with its series cut at ``k`` samples (of its class: a cavity node's result keeps
    its summary, the real-time figures of a real-time run)."""
    return dataclasses.replace(r, series=r.series.truncated(k))

