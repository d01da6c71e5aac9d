"""One bag from two: a second storage file added to a rosbag2 bag directory.

rosbag2 lists the storage files of a bag in ``metadata.yaml`` (``relative_file_paths`` and
``files``, as for a split bag); every reader of the bag (``ros2 bag``, the ``mcap`` readers
file by file, :mod:`virtual_cavity.storage.reader`) then sees one bag.  The time master
writes the run's own topics into ``<bag>/<bag>_0.mcap``; the recorder of extra topics (a
foreign controller's diagnostics, ``vcav run --record-extra``) writes a bag of its own beside
it; :func:`add_storage_file` moves that bag's storage file into the run's bag as
``<bag>_1.mcap`` and merges the metadata.  The two files cover the same time: a reader that
reads the files one after the other gives the extra topics after the run's own messages.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from virtual_cavity.storage.layout import METADATA_FILENAME, BagError, _dump_yaml
from virtual_cavity.storage.reader import _load_metadata_yaml

_KEY = 'rosbag2_bagfile_information'


def _info(bag_dir: Path) -> dict:
    f = bag_dir / METADATA_FILENAME
    if not f.is_file():
        raise BagError(f'{bag_dir}: no {METADATA_FILENAME} (the bag is not finalised)')
    return _load_metadata_yaml(f)


def add_storage_file(bag_dir, other_dir) -> Path:
    """Move the storage file of the finalised bag ``other_dir`` into the finalised bag
    ``bag_dir`` as its next file (``<bag>_<n>.mcap``) and merge the two ``metadata.yaml``:
    files, topics with their counts (a topic in both is one topic), message count, start
    and duration; ``bag_dir``'s custom data and distro win.  ``other_dir`` is removed.
    Returns the path of the moved file.  BagError (naming the bag) when either is not a
    finalised single-file bag, or a topic of both has two types.
    """
    bag_dir, other_dir = Path(bag_dir), Path(other_dir)
    main, extra = _info(bag_dir), _info(other_dir)
    rel = list(extra.get('relative_file_paths') or [])
    if len(rel) != 1 or not (other_dir / Path(rel[0]).name).is_file():
        raise BagError(f'{other_dir}: {METADATA_FILENAME} must list one storage file in the '
                       f'directory (relative_file_paths: {rel})')
    types = {t['topic_metadata']['name']: t['topic_metadata']['type']
             for t in main.get('topics_with_message_count') or []}
    for t in extra.get('topics_with_message_count') or []:
        name, typ = t['topic_metadata']['name'], t['topic_metadata']['type']
        if name in types and types[name] != typ:
            raise BagError(f'{other_dir}: topic {name} has type {typ}, in {bag_dir} {types[name]}')
    files = list(main.get('relative_file_paths') or [])
    new_name = f'{bag_dir.name}_{len(files)}.mcap'
    if (bag_dir / new_name).exists():
        raise BagError(f'{bag_dir}: {new_name} exists already')

    merged = dict(main)
    merged['relative_file_paths'] = files + [new_name]
    extra_files = [dict(f, path=new_name) for f in (extra.get('files') or [])]
    merged['files'] = list(main.get('files') or []) + extra_files
    topics = [dict(t) for t in main.get('topics_with_message_count') or []]
    index = {t['topic_metadata']['name']: t for t in topics}
    for t in extra.get('topics_with_message_count') or []:
        name = t['topic_metadata']['name']
        if name in index:
            index[name]['message_count'] = int(index[name]['message_count']) + int(t['message_count'])
        else:
            topics.append(dict(t))
    merged['topics_with_message_count'] = topics
    n_main, n_extra = int(main.get('message_count') or 0), int(extra.get('message_count') or 0)
    merged['message_count'] = n_main + n_extra
    spans = []
    for doc, n in ((main, n_main), (extra, n_extra)):
        if n:
            t0 = int(doc['starting_time']['nanoseconds_since_epoch'])
            spans.append((t0, t0 + int(doc['duration']['nanoseconds'])))
    if spans:
        t0, t1 = min(a for a, _ in spans), max(b for _, b in spans)
        merged['starting_time'] = {'nanoseconds_since_epoch': t0}
        merged['duration'] = {'nanoseconds': t1 - t0}

    target = bag_dir / new_name
    shutil.move(str(other_dir / Path(rel[0]).name), str(target))
    tmp = bag_dir / (METADATA_FILENAME + '.tmp')
    tmp.write_text(_dump_yaml({_KEY: merged}), encoding='utf-8')
    os.replace(tmp, bag_dir / METADATA_FILENAME)
    shutil.rmtree(other_dir)
    return target
