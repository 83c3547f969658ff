"""Grasp-point error of each selection mode of a dense predictor, beside two baselines.

    .venv/bin/python bench/grasp_selection.py --checkpoint models/checkpoints/wrapping_dense_predictor.pt \
        --data data/wrapping_train [--seeds-from RUN.json | --seeds 5 17 ...] [--exclude-train-of RUN.json ...]

On demonstrations of ``--data`` (default: the validation seeds of the checkpoint's own run,
``<checkpoint stem>.json``), the checkpoint's per-point probabilities for the initial cloud
and the demonstrated final cloud are read off by every mode of
:data:`~defgoal_sys.nets.dense_predictor.GRASP_MODES` (argmax, weighted, region), and each
pick's distance to the demonstrated grasp point is measured (mm, per arm). Beside them:

* ``centroid``: the current cloud's point nearest its centroid (the shipped-model test's
  baseline);
* ``mean_offset``: the mean grasp offset from the cloud centroid, per arm, over the
  checkpoint's training demos (the mean-label predictor), snapped to the nearest cloud point.

``--exclude-train-of`` drops seeds another run trained on, so two checkpoints can be
compared on demos neither saw. Prints one JSON line per mode: median, mean and q75 (mm)
over every (demo, arm).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.nets.dense_predictor import GRASP_MODES, GraspPipeline, select_grasp_points

LOGGER = logging.getLogger("bench.grasp_selection")


def _grasp_points(record) -> np.ndarray:
    """The demonstrated ``(A, 3)`` grasp points (m) of a record, one arm or several."""
    points = record.extras.get("grasp_points_W", record.extras.get("grasp_point_W"))
    return np.asarray(points, float).reshape(-1, 3)


def _nearest(cloud: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The ``cloud`` point nearest each of ``points`` ``(A, 3)``."""
    return cloud[np.linalg.norm(cloud[None] - points[:, None], axis=2).argmin(axis=1)]


def main(argv: list[str] | None = None) -> int:
    """Measures and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="dataset directory with the demos")
    parser.add_argument("--seeds-from", type=Path, default=None,
                        help="run JSON whose val_seeds to use (default: the checkpoint's own)")
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="explicit demo seeds")
    parser.add_argument("--exclude-train-of", type=Path, action="append", default=[],
                        help="run JSON whose train_seeds are dropped (repeatable)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(1)
    run = json.loads(args.checkpoint.with_suffix(".json").read_text())
    dataset = DemoDataset(args.data)
    if args.seeds is not None:
        seeds = list(args.seeds)
    else:
        source = run if args.seeds_from is None else json.loads(args.seeds_from.read_text())
        seeds = list(source["val_seeds"])
    excluded = set(run["train_seeds"])
    for path in args.exclude_train_of:
        excluded |= set(json.loads(path.read_text())["train_seeds"])
    available = set(dataset.seeds)
    seeds = [seed for seed in seeds if seed in available and seed not in excluded]
    if not seeds:
        parser.error("no demo left to evaluate (check --data, --seeds and the exclusions)")
    offsets = [(_grasp_points(r) - r.initial_object_cloud.mean(axis=0))
               for r in (dataset.get(s) for s in run["train_seeds"] if s in available)]
    if not offsets:
        parser.error("--data holds none of the checkpoint's training demos (needed for the mean-offset baseline)")
    mean_offset = np.mean(offsets, axis=0)
    pipeline = GraspPipeline.from_checkpoint(args.checkpoint)
    neighbours = pipeline.model.config.grasp_neighbours
    errors: dict[str, list[float]] = {name: [] for name in (*GRASP_MODES, "centroid", "mean_offset")}
    for seed in seeds:
        record = dataset.get(seed)
        demonstrated = _grasp_points(record)
        current = np.asarray(record.initial_object_cloud, np.float32)
        points, probabilities = pipeline.probabilities(current, np.asarray(record.final_object_cloud, np.float32))
        for mode in GRASP_MODES:
            chosen = select_grasp_points(torch.from_numpy(points).double()[None],
                                         torch.from_numpy(probabilities).double()[None], mode, neighbours)[0].numpy()
            errors[mode] += list(1e3 * np.linalg.norm(chosen - demonstrated, axis=1))
        centre = current.mean(axis=0)
        errors["centroid"] += list(1e3 * np.linalg.norm(_nearest(current, centre[None]) - demonstrated, axis=1))
        errors["mean_offset"] += list(1e3 * np.linalg.norm(_nearest(current, centre + mean_offset) - demonstrated,
                                                           axis=1))
    for name, values in errors.items():
        values = np.asarray(values)
        print(json.dumps({"what": "grasp_error", "checkpoint": str(args.checkpoint), "selection": name,
                          "configured": name == pipeline.model.config.grasp_selection, "demos": len(seeds),
                          "median_mm": float(np.median(values)), "mean_mm": float(values.mean()),
                          "q75_mm": float(np.percentile(values, 75))}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
