"""A cryomodule's replayed recordings: the shared disturbance replayed from a recording
(``cryomodule.shared_source: bag``, ``shared_bag_path``) and each cavity's own microphonics
from one (``cryomodule.microphonics_bag_paths``), read and refused as a single cavity's
``microphonics.source: bag`` is (:func:`virtual_cavity.sim.recording.recorded_microphonics`:
the microphonics part of a recorded run at the run's sample time), the key and the file named;
each read once per process (:func:`virtual_cavity.sim.engine.read_recorded`: the check before
a run, the run and its open-loop twin share it).

A module of its own: the recording reader imports
:mod:`virtual_cavity.sim.cryomodule_shared` (a cavity's bag recomputes the shared disturbance),
so that module reads no recording; this one does and hands it over.
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.model.microphonics import DisturbanceExhausted
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_shared import SharedInjection
from virtual_cavity.sim.engine import read_recorded
from virtual_cavity.storage.bag import BagError

#: the key of the shared disturbance's recording
SHARED_KEY = f'/**.{CM.SECTION}.shared_bag_path'


def read_recording(key: str, path: str, ts_s: float, n: int | None = None) -> np.ndarray:
    """The microphonics part [Hz per sample] of the recording ``path`` that the cryomodule key
    ``key`` names, refused as the single cavity refuses it: a BagError when it cannot be read
    or was recorded at another sample time than ``ts_s`` [s], DisturbanceExhausted when it has
    fewer than ``n`` samples (the run's); the message starts with the key and the file."""
    try:
        rec = read_recorded(path, ts_s)
    except (BagError, OSError) as e:
        raise BagError(f'{key} {path}: {e}') from None
    if n is not None and len(rec) < n:
        raise DisturbanceExhausted(
            f'{key} {path}: the recording has {len(rec)} samples ({len(rec) * ts_s:g} s), the '
            f'run needs {n} ({n * ts_s:g} s)')
    return rec


def check_recordings(cms: CM.CryomoduleScenario, n: int) -> None:
    """Read every recording the run of ``n`` samples replays
    (:func:`virtual_cavity.sim.cryomodule.recordings`) and refuse one that is unreadable, of
    another sample time or too short (:func:`read_recording`): before anything runs, as ``vcav
    run`` of a single cavity does."""
    for key, path in CM.recordings(cms.cm):
        read_recording(key, path, cms.base.plant.ts_s, n)


def shared_recording(cms: CM.CryomoduleScenario, n: int | None = None) -> np.ndarray | None:
    """The replayed shared disturbance [Hz per sample] (``shared_source: bag``), checked
    against the run's ``n`` samples; None with ``shared_source: model``."""
    if cms.cm.shared_source != 'bag':
        return None
    return read_recording(SHARED_KEY, cms.cm.shared_bag_path, cms.base.plant.ts_s, n)


def shared_injection(cms: CM.CryomoduleScenario, n: int) -> SharedInjection:
    """The :class:`~virtual_cavity.sim.cryomodule_shared.SharedInjection` of a run of ``n``
    steps, its recording read (:func:`shared_recording`): what every engine injects."""
    return SharedInjection(cms, n, shared_recording(cms, n))
