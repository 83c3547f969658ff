"""Benchmark of the demonstration dataset: encode, durable write, read, scan, collect.

Prints one JSON line per measurement (medians over repetitions, in ms or demos/s) with a
ratio against a baseline measured in the same run:

* ``encode``: ``encode_record`` (HDF5 + Fletcher-32) vs ``np.savez`` of the same arrays.
* ``atomic_write``: tmp + fsync + rename + directory fsync vs a plain ``write_bytes``.
* ``read``: ``read_demo_file`` (validated record) vs ``np.load`` of the savez image.
* ``scan``: ``DemoDataset(dir)`` header scan, per file.
* ``goal_arrays``: ``goal_training_arrays`` per demo at 512 points (FPS).
* ``collect``: end-to-end CLI throughput with a zero-sleep synthetic demonstrator,
  1 vs 2 local workers (the collector's own overhead per demo).

Run: ``.venv/bin/python bench/dataset_io.py [--repeats 30] [--scan-files 200]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.data.atomic_io import atomic_write_bytes
from defgoal_sys.data.dataset import DEMOS_DIR, DatasetMeta, DemoDataset, write_meta
from defgoal_sys.data.hdf5_format import demo_file_name, encode_record, read_demo_file
from defgoal_sys.data.record import DemoRecord

REPO_ROOT = Path(__file__).resolve().parents[1]


def retraction_sized_record(seed: int) -> DemoRecord:
    """A record the size of a default retraction demo (2,048-point clouds, 6 waypoints)."""
    generator = np.random.default_rng(seed)

    def cloud(count: int) -> np.ndarray:
        return (0.05 * generator.standard_normal((count, 3))).astype(np.float32)

    return DemoRecord(
        task="retraction", seed=seed, initial_object_cloud=cloud(2048), context_cloud=cloud(300),
        final_object_cloud=cloud(2048), waypoint_clouds=[cloud(2048) for _ in range(6)],
        success_percentage=100.0, success=True, scene_params={"seed": seed},
        extras={"final_vertices_W": cloud(297), "grasp_point_W": cloud(1)[0],
                "tool_tip_trajectory_W": cloud(48)},
    )


def median_ms(function: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``function`` in milliseconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def emit(name: str, **values: object) -> None:
    """Prints one JSON result line."""
    print(json.dumps({"bench": name, **values}), flush=True)


def _savez_bytes(record: DemoRecord) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, initial=record.initial_object_cloud, context=record.context_cloud,
             final=record.final_object_cloud, waypoints=np.concatenate(record.waypoint_clouds))
    return buffer.getvalue()


def bench_file_ops(work: Path, repeats: int) -> None:
    """encode / atomic_write / read vs their baselines."""
    record = retraction_sized_record(0)
    payload = encode_record(record, "train")
    baseline_payload = _savez_bytes(record)
    encode = median_ms(lambda: encode_record(record, "train"), repeats)
    savez = median_ms(lambda: _savez_bytes(record), repeats)
    emit("encode", ms=round(encode, 3), baseline_savez_ms=round(savez, 3),
         ratio=round(encode / savez, 2), file_kb=round(len(payload) / 1024, 1))
    counter = iter(range(10**9))
    atomic = median_ms(lambda: atomic_write_bytes(work / f"a{next(counter)}", payload), repeats)
    plain = median_ms(lambda: (work / f"p{next(counter)}").write_bytes(payload), repeats)
    emit("atomic_write", ms=round(atomic, 3), baseline_plain_write_ms=round(plain, 3),
         ratio=round(atomic / plain, 2))
    path = atomic_write_bytes(work / demo_file_name(0), payload)
    npz_path = work / "baseline.npz"
    npz_path.write_bytes(baseline_payload)
    read = median_ms(lambda: read_demo_file(path), repeats)
    load = median_ms(lambda: dict(np.load(npz_path)), repeats)
    emit("read", ms=round(read, 3), baseline_npz_load_ms=round(load, 3),
         ratio=round(read / load, 2))


def bench_dataset(work: Path, num_files: int, repeats: int) -> None:
    """Header scan per file and goal-array preparation per demo."""
    root = work / "dataset"
    (root / DEMOS_DIR).mkdir(parents=True)
    write_meta(root, DatasetMeta(task="retraction", split="train", demo_function="x:y"))
    for seed in range(num_files):
        payload = encode_record(retraction_sized_record(seed), "train")
        atomic_write_bytes(root / DEMOS_DIR / demo_file_name(seed), payload)
    scan = median_ms(lambda: DemoDataset(root), max(3, repeats // 10))
    emit("scan", files=num_files, ms_total=round(scan, 2), ms_per_file=round(scan / num_files, 3))
    dataset = DemoDataset(root)
    seeds = dataset.seeds[:10]
    arrays = median_ms(lambda: dataset.goal_training_arrays(seeds), max(3, repeats // 10))
    emit("goal_arrays", demos=len(seeds), num_points=512, ms_per_demo=round(arrays / 10, 2))


def bench_collect(work: Path, demos: int) -> None:
    """CLI throughput (demos/s) with a zero-sleep synthetic demonstrator, 1 vs 2 workers."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    rates = {}
    for workers in (1, 2):
        out = work / f"collect_{workers}"
        command = [sys.executable, "-m", "defgoal_sys.collect", "synthetic", "--demos",
                   str(demos), "--out", str(out), "--workers", str(workers), "--no-progress",
                   "--log-level", "ERROR", "--demo-fn",
                   "tests.data.synthetic_demo:run_demonstration", "--set", "sleep_s=0",
                   "--set", "max_points=2048"]
        result = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True,
                                text=True, check=True)
        summary = json.loads(result.stdout.strip().splitlines()[-1])
        rates[workers] = summary["attempts"] / summary["wall_s"]
        emit("collect", workers=workers, demos=summary["demos"], attempts=summary["attempts"],
             wall_s=summary["wall_s"], attempts_per_s=round(rates[workers], 1))
    emit("collect_ratio", workers_2_vs_1=round(rates[2] / rates[1], 2))


def main() -> None:
    """Runs every measurement."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--scan-files", type=int, default=200)
    parser.add_argument("--collect-demos", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as directory:
        work = Path(directory)
        bench_file_ops(work, args.repeats)
        bench_dataset(work, args.scan_files, args.repeats)
        bench_collect(work, args.collect_demos)


if __name__ == "__main__":
    main()
