"""A cryomodule's shared disturbance: its values (:class:`SharedDisturbance`, the in-process
engine's), their injection into a cavity's plant step by step (:class:`SharedInjection`, the
cryomodule over ROS 2) and a cavity's static offset at every sample (:func:`cavity_offsets`, for
reading a cavity's recording): one module the recording reader can import without the engine.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from virtual_cavity.model import stepcore as core
from virtual_cavity.model.noise import NormalStream
from virtual_cavity.model.plant import build_model
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cmblock import shared_block


class SharedDisturbance:
    """The shared disturbance of a cryomodule, block by block (its own model tables, state and
    normals; with ``shared_source: bag`` the replayed recording ``recorded`` [Hz per sample],
    read by :func:`virtual_cavity.sim.cryomodule_replay.shared_recording`: this module is
    imported by the recording reader, so it reads no recording itself)."""

    def __init__(self, cms: CM.CryomoduleScenario, recorded=None):
        p = CM.shared_plant(cms)
        if cms.cm.shared_source == 'bag' and recorded is None:
            raise ValueError("cryomodule.shared_source is 'bag': the recording must be given "
                             '(virtual_cavity.sim.cryomodule_replay.shared_recording)')
        self.mf, self.mi, self.rec, _micro, _pre = build_model(p, 1,
                                                               recorded_microphonics=recorded)
        self.sf, _si = core.new_state(self.mi, 0.0)
        self.on = bool(self.mi[core.RANDOM_ON] or self.mi[core.LINE_ON]
                       or self.mi[core.HAS_REC])
        self.stream = NormalStream(CM.shared_seed(cms.base.run.seed),
                                   max(1, int(self.mi[core.N_MIC])))

    def values(self, k_first: int, m: int) -> np.ndarray:
        """The shared disturbance of steps k_first .. k_first + m - 1 [Hz]."""
        out = np.empty(m)
        normals = (self.stream.normals(m) if self.mi[core.RANDOM_ON]
                   else np.zeros((1, 1)))
        shared_block(self.mf, self.mi, self.sf, self.rec, normals, k_first, out)
        return out


class SharedInjection:
    """The shared disturbance of a run of ``n`` steps (``shared_hz``, 0 at sample 0, as the
    in-process engine returns it) and each cavity's weight; :meth:`injector` gives the
    ``inject(k)`` of cavity c's plant (None when the disturbance is off: nothing is injected,
    as in-process).  ``recorded``: the replayed recording (:class:`SharedDisturbance`;
    :func:`virtual_cavity.sim.cryomodule_replay.shared_injection` reads it)."""

    def __init__(self, cms: CM.CryomoduleScenario, n: int, recorded=None):
        self.n = int(n)
        self.weights = CM.weights(cms.cm)
        self.on = CM.shared_on(cms.cm)
        self.shared_hz = np.zeros(self.n)
        if self.on and self.n > 1:
            # step s's value is the s-th of the stream however the blocks cut it
            # (NormalStream, one shared_block step per value): steps 1 .. n-1 in one call
            self.shared_hz[1:] = SharedDisturbance(cms, recorded).values(1, self.n - 1)

    def injector(self, c: int, plant):
        """``inject(k)``: cavity c's static offset for step k + 1 (before the RF half of step
        k), ``offset0 + w_c x shared[k + 1]`` while k + 1 < n; None when nothing is injected."""
        if not self.on:
            return None
        offset0 = plant.offset_hz
        w = float(self.weights[c])
        shared = self.shared_hz
        n = self.n
        sf = plant.sf

        def inject(k: int) -> None:
            if k + 1 < n:
                sf[core.OFFSET] = offset0 + w * shared[k + 1]
        return inject

def cavity_offsets(cryomodule_text: str, c: int, offset0: float, n: int,
                   read=None) -> np.ndarray:
    """Cavity c's static offset at each of ``n`` samples [Hz] in a run of the cryomodule file
    ``cryomodule_text`` (a recording's provenance): ``offset0`` at sample 0, then ``offset0 +
    w_c x shared[k]`` (the value its plant had, :meth:`SharedInjection.injector`), so that a
    cavity's recorded parts give its true detuning bit for bit.  ``read(path, ts_s)``: the
    microphonics part of a recording (the reader's
    :func:`~virtual_cavity.sim.recording.recorded_microphonics`), for a module whose shared
    disturbance was replayed (``shared_source: bag``: the file names the recording)."""
    out = np.full(n, float(offset0))
    inj = cavity_injection(cryomodule_text, c, n, read)
    if inj is not None:
        out[1:] = float(offset0) + inj[1:]
    return out


def module_of(cryomodule_text: str) -> CM.CryomoduleScenario:
    """The cryomodule of a recording's provenance (the module file's text)."""
    with tempfile.TemporaryDirectory(prefix='vcav-cm-') as d:
        f = Path(d) / 'cryomodule.yaml'
        f.write_text(cryomodule_text)
        return CM.load_cryomodule(f)


def cavity_injection(cryomodule_text: str, c: int, n: int, read=None) -> np.ndarray | None:
    """Cavity c's detuning injection ``w_c x shared[k]`` at each of ``n`` steps [Hz] in a run
    of the cryomodule file ``cryomodule_text`` (a recording's provenance), as its run injected
    it (the real-time loop: :meth:`virtual_cavity.sim.realtime.HeldPiezoLoop.inject`); None
    when the module has no shared disturbance.  ``read``: as :func:`cavity_offsets`'s.
    ValueError for a cavity not of the module."""
    cms = module_of(cryomodule_text)
    if not 0 <= c < cms.n:
        raise ValueError(f'cavity {c} of {cms.n}')
    rec = None
    if cms.cm.shared_source == 'bag':
        if read is None:
            raise ValueError('the shared disturbance was replayed: a reader of its recording '
                             'is needed')
        rec = read(cms.cm.shared_bag_path, cms.base.plant.ts_s)
    sh = SharedInjection(cms, n, rec)
    return float(sh.weights[c]) * sh.shared_hz if sh.on else None
