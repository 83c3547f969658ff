"""Demonstration datasets: record type, on-disk format, reader, split and collection.

Modules:
    record: :class:`~defgoal_sys.data.record.DemoRecord`, the validated demo record.
    hdf5_format: one demo per HDF5 file (robomimic-style layout), encode/read.
    atomic_io: atomic file writes and line-atomic JSONL logs.
    dataset: the dataset directory (``meta.json``, logs) and
        :class:`~defgoal_sys.data.dataset.DemoDataset`.
    split: train seeds, the 100 held-out test seeds, random training subsets.
    demo_functions: task name -> ``"module:function"`` demonstration function, resolved.
    demonstrations: the registered demonstration functions (scripted and random-action
        episodes -> records).
    workers: per-seed job and the local-process / Ray back-ends.
    collector: the resumable collection loop behind ``python -m defgoal_sys.collect``.
    cloud_files: PLY / PCD / NPZ / NPY point-cloud readers that validate what they read.
    importer: real recordings -> dataset (``python -m defgoal_sys.collect import``).
    servo_pairs: (current, goal, action) pairs for DeformerNet from random-action records.

See ``docs/dataset.md`` for the format.
"""
