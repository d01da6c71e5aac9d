"""The recordings of a cryomodule run: a bag per cavity (``bag/cav<i>``) and, in the vector_sum
topology, the vector-sum namespace's bag (``bag/vector_sum``), for either engine.

A cavity's bag is a single-cavity recording (the contract's topics without the namespace, as
the cavity node of a distributed run writes it: :class:`virtual_cavity.sim.recording.BagSink`),
its provenance the cavity's scenario plus the resolved cryomodule file and the cavity's index
(:func:`cavity_provenance`), from which ``series_from_bag`` recomputes the shared disturbance in
the true detuning.  Its ``/llrf/drive`` is the drive the plant used: the cavity's LLRF's answer
(per_cavity) or the vector-sum loop's drive split to it (vector_sum), so that the bag gives
the cavity's series whole in both topologies.  ``/clock`` is in cavity 0's bag only (one
simulated clock, as cavity 0's node alone publishes it).

The vector-sum bag holds what the vector-sum namespace's contract carries: ``/cavity/probe``
the measured vector sum (the controller's input), ``/cavity/truth/probe`` the true one (where
the chain is not ideal; else the two are one), ``/llrf/drive`` the controller's drive, and
``/cavity/status``; :func:`vector_sum_from_bag` reads it back.

:class:`CryomoduleBags` writes them from the in-process engine's blocks
(:func:`virtual_cavity.sim.cryomodule_engine.run_cryomodule`'s ``record``), with the writer of
a single-cavity run in-process: one :class:`BagSink` per bag, each with its writer thread.
"""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.recording import (CLOCK_EVERY, CRYOMODULE_CAVITY_KEY, CRYOMODULE_KEY,
                                          RUN_CHUNK_SIZE, BagSink, provenance, recording_topics,
                                          series_from_bag)
from virtual_cavity.sim.series import Series

#: the vector-sum namespace's bag in a run's bag directory
VECTOR_SUM_BAG = 'vector_sum'
#: the run_provenance key of the vector-sum bag: the resolved cryomodule file (its text); not
#: :data:`~virtual_cavity.sim.recording.CRYOMODULE_KEY`, which names a cavity's recording
VECTOR_SUM_KEY = 'cryomodule_vector_sum'
#: the topics of the vector-sum bag (the truth dropped with an ideal chain, by BagSink)
VECTOR_SUM_TOPICS = (T.PROBE, T.TRUTH_PROBE, T.DRIVE)
#: the series fields of the vector-sum bag and the keys of the run's vector sum
VECTOR_SUM_FIELDS = ('probe', 'probe_measured', 'drive')


def cavity_bag(bag_dir, i: int) -> Path:
    """Cavity i's bag in a run's bag directory."""
    return Path(bag_dir) / f'cav{int(i)}'


def cavity_bags(bag_dir) -> list[Path]:
    """The cavities' finalised bags in ``bag_dir`` (``cav<i>``), in cavity order."""
    bags = sorted(Path(bag_dir).glob('cav*'), key=lambda p: int(p.name[3:])
                  if p.name[3:].isdigit() else -1)
    return [b for b in bags if b.name[3:].isdigit() and (b / 'metadata.yaml').is_file()]


def cavity_topics(analysis: bool = True, clock_every: int = CLOCK_EVERY) -> tuple[str, ...]:
    """The topics of a cavity's bag: a single cavity's with both answers (the drive is
    recorded as the plant used it in either topology); /clock only with ``clock_every``."""
    return recording_topics(analysis, ('llrf', 'tuner'), clock_every)


def cavity_provenance(sc, cryomodule_text: str, i: int, engine: str) -> dict[str, str]:
    """Cavity i's run_provenance: its scenario's, the cryomodule file and its index."""
    return {**provenance(sc, engine), CRYOMODULE_KEY: cryomodule_text,
            CRYOMODULE_CAVITY_KEY: str(int(i))}


def vector_sum_scenario(cms: CM.CryomoduleScenario):
    """The vector-sum controller's scenario: the base's (the nominal plant, whose B0 builds the
    LLRF) without the quench detector, as the in-process engine builds it
    (``cryomodule_engine.vector_sum_parts``: the vector sum of detuned cavities is not one
    cavity)."""
    base = cms.base
    return dataclasses.replace(base, llrf=dataclasses.replace(base.llrf, quench_detector=False))


def vector_sum_provenance(cms: CM.CryomoduleScenario, cryomodule_text: str,
                          engine: str) -> dict[str, str]:
    """The vector-sum bag's run_provenance: the controller's scenario's and the cryomodule."""
    return {**provenance(vector_sum_scenario(cms), engine), VECTOR_SUM_KEY: cryomodule_text}


def vector_sum_from_bag(path) -> dict[str, np.ndarray]:
    """The vector sum of a run from its vector-sum bag: ``t_s`` [s] (the stamps), ``probe`` and
    ``probe_measured`` [V], ``drive`` (the controller's) per step."""
    ser = series_from_bag(path)
    return {'t_s': ser.t_s, **{key: ser.data[key] for key in VECTOR_SUM_FIELDS}}


class CryomoduleBags:
    """The bags of an in-process cryomodule run (module docstring), in ``bag_dir`` (an old one
    removed).  :meth:`write` hands each block of the run to the writers (views of the run's
    arrays, which the engine never writes again: no copy), :meth:`close` finalises every bag
    with its cavity's status (the vector sum's with the module's), :meth:`fail` with 'failed'.
    ``compression`` and ``analysis`` as a single cavity's bag (``vcav run --bag-compression``,
    ``--bag-topics``)."""

    def __init__(self, bag_dir, cms: CM.CryomoduleScenario, engine: str = 'inprocess',
                 compression: str | None = None, analysis: bool = True):
        self.bag_dir = Path(bag_dir)
        if self.bag_dir.exists():
            shutil.rmtree(self.bag_dir)
        self.ts = cms.base.plant.ts_s
        text = CM.params_text(cms)
        kw = dict(compression=compression, chunk_size=RUN_CHUNK_SIZE, direct_io=True,
                  queue_blocks=0)
        self.sinks: list[BagSink] = []
        self.vs_sink = None
        self._vs_ser = None
        try:
            for i, sc in enumerate(CM.cavity_scenarios(cms)):
                every = CLOCK_EVERY if i == 0 else 0
                self.sinks.append(BagSink(cavity_bag(bag_dir, i), sc, engine, clock_every=every,
                                          topics=cavity_topics(analysis, every),
                                          provenance_record=cavity_provenance(sc, text, i,
                                                                              engine), **kw))
            if cms.cm.topology == 'vector_sum':
                self.vs_sink = BagSink(self.bag_dir / VECTOR_SUM_BAG, vector_sum_scenario(cms),
                                       engine, clock_every=0, topics=VECTOR_SUM_TOPICS,
                                       provenance_record=vector_sum_provenance(cms, text, engine),
                                       **kw)
        except BaseException as e:
            self.fail(f'the recording could not be opened: {e}')
            raise

    def all_sinks(self) -> list[BagSink]:
        """Every bag's sink, the cavities' first."""
        return self.sinks + ([self.vs_sink] if self.vs_sink is not None else [])

    def write(self, whole: dict, vs: dict, k0: int, m: int) -> None:
        """Samples k0 .. k0 + m - 1 of the run: ``whole`` the engine's (cavities, samples)
        arrays by field, ``vs`` its vector-sum arrays (the whole run's, by key)."""
        for c, sink in enumerate(self.sinks):
            sink.write_block_view(Series(self.ts, {f: a[c, k0:k0 + m]
                                                   for f, a in whole.items()}), k0)
        if self.vs_sink is None:
            return
        if self._vs_ser is None:        # the other fields: not recorded (zeros)
            empty = Series.empty(len(vs['drive']), self.ts)
            self._vs_ser = {**empty.data, **{key: vs[key] for key in VECTOR_SUM_FIELDS}}
        self.vs_sink.write_block_view(Series(self.ts, {f: a[k0:k0 + m]
                                                       for f, a in self._vs_ser.items()}), k0)

    def close(self, res) -> None:
        """Finalise every bag: each cavity's with its status and reason (and the clipped piezo
        commands, as a cavity node's), the vector sum's with the module's (``res`` a
        :class:`~virtual_cavity.sim.cryomodule_engine.CryomoduleResult`)."""
        # local: the engine's notes (sim.engine loads the kernels; this module does not need them)
        from virtual_cavity.sim.engine import clip_note, with_note
        ends = [(r.status, with_note(r.reason, clip_note(r.piezo_clip_count)), r.stopped_at_s)
                for r in res.cavities]
        if self.vs_sink is not None:
            ends.append((res.status, res.reason, res.stopped_at_s))
        self._close_all(ends)

    def fail(self, reason: str) -> None:
        """Finalise every bag opened with the status 'failed' and ``reason``."""
        self._close_all([('failed', reason, None)] * len(self.all_sinks()))

    def _close_all(self, ends) -> None:
        """Close each sink with its (status, reason, stopped); every one is closed, then the
        first writer's error is raised."""
        first = None
        for sink, (status, reason, stopped) in zip(self.all_sinks(), ends):
            try:
                sink.close(status, reason, stopped)
            except Exception as e:  # noqa: BLE001 - the others are closed first
                first = first or e
        if first is not None:
            raise first
