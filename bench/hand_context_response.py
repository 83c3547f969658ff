"""Does a hand-task DefGoalNet use the hand it is given? Two probes on recorded test demos.

    .venv/bin/python bench/hand_context_response.py CHECKPOINT.pt [CHECKPOINT.pt ...] \\
        [--data data/hand_retraction_test]

* **Own hand against another scene's hand.** For every demo the goal is predicted from its
  own current and hand clouds, and again with the hand cloud of the next demo in the set
  (cyclically), the current cloud kept. Reported: the median symmetric mean
  nearest-neighbour distance (mm) of each prediction to the demonstrated final cloud
  (downsampled to the model's point count), the share of demos where the own hand's goal
  is closer, and the median distance between the two predictions (mm). A context-blind
  model gives the same goal both ways (share 0, change 0). The same with the next demo's
  current (tissue) cloud, moved onto this demo's centroid, and this demo's own hand
  (``other_tissue_*``), and the median distance of the goal from the current cloud.
* **Heading.** The demonstrated and predicted goals' side lift (mean height of the -x half
  minus the +x half, tissue frame, mm) regressed on the hand's sampled yaw (deg): the
  demonstrator lifts the side the hand turns towards, so a model that reads the hand's
  heading has a positive slope. Reported: the slope (mm/deg) with a 95 % bootstrap
  interval (2,000 resamples, seed 0) and the correlation of the predicted lift with the
  demonstrated one. Demos whose goal lies wholly on one side are skipped for the lift.

Prints one JSON line per checkpoint and one for the demonstrator.
"""

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.nets.processor import GoalPredictorPipeline, downsample_cloud
from defgoal_sys.ops.chamfer import mean_nn_distance_m
from defgoal_sys.scenario import load_scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params, side_lift_m

LOGGER = logging.getLogger("bench.hand_context_response")
MM_PER_M = 1000.0
BOOTSTRAP_RESAMPLES = 2000


def slope_summary(yaw_deg: np.ndarray, lift_mm: np.ndarray, reference_mm: np.ndarray) -> dict:
    """Least-squares slope of lift on yaw, its bootstrap interval and the correlation with
    the demonstrated lift, over the demos where both lifts are finite."""
    keep = np.isfinite(lift_mm) & np.isfinite(reference_mm)
    x, y = yaw_deg[keep], lift_mm[keep]
    rng = np.random.default_rng(0)
    resampled = []
    for _ in range(BOOTSTRAP_RESAMPLES):
        index = rng.integers(0, len(x), len(x))
        resampled.append(np.polyfit(x[index], y[index], 1)[0])
    low, high = np.percentile(resampled, [2.5, 97.5])
    return {"lift_demos": int(keep.sum()), "yaw_slope_mm_per_deg": round(float(np.polyfit(x, y, 1)[0]), 4),
            "yaw_slope_95ci": [round(float(low), 4), round(float(high), 4)],
            "lift_corr_with_demonstrated": round(float(np.corrcoef(y, reference_mm[keep])[0, 1]), 3)}


def main() -> None:
    """Runs both probes; see the module docstring."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="hand-task DefGoalNet checkpoints")
    parser.add_argument("--data", type=Path, default=Path("data/hand_retraction_test"), help="recorded demos")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    dataset = DemoDataset(args.data)
    records = [dataset.get(seed) for seed in dataset.seeds]
    if len(records) < 3:
        raise SystemExit(f"{args.data}: expected at least 3 demos, got {len(records)}")
    scenario = load_scenario(task="hand_retraction")
    params = [sample_hand_retraction_params(scenario, r.seed) for r in records]
    layouts = [make_hand_retraction_layout(scenario, p) for p in params]
    yaw_deg = np.degrees([p.hand_yaw_rad for p in params])
    demonstrated = MM_PER_M * np.array([side_lift_m(r.final_object_cloud, lay) for r, lay in zip(records, layouts)])
    print(json.dumps({"what": "demonstrator", "data": str(args.data), "demos": len(records),
                      **slope_summary(yaw_deg, demonstrated, demonstrated)}), flush=True)
    for path in args.checkpoints:
        pipeline = GoalPredictorPipeline.from_checkpoint(path)
        own, other, change, lift, other_tissue, tissue_change, to_current = [], [], [], [], [], [], []
        for index, record in enumerate(records):
            reference = downsample_cloud(record.final_object_cloud, pipeline.num_points)
            goal = pipeline.predict(record.initial_object_cloud, record.context_cloud)
            swapped = pipeline.predict(record.initial_object_cloud, records[(index + 1) % len(records)].context_cloud)
            own.append(MM_PER_M * mean_nn_distance_m(goal, reference))
            other.append(MM_PER_M * mean_nn_distance_m(swapped, reference))
            change.append(MM_PER_M * mean_nn_distance_m(goal, swapped))
            lift.append(MM_PER_M * side_lift_m(goal, layouts[index]))
            next_current = records[(index + 1) % len(records)].initial_object_cloud
            moved = next_current - next_current.mean(axis=0) + record.initial_object_cloud.mean(axis=0)
            from_moved = pipeline.predict(moved.astype(np.float32), record.context_cloud)
            other_tissue.append(MM_PER_M * mean_nn_distance_m(from_moved, reference))
            tissue_change.append(MM_PER_M * mean_nn_distance_m(goal, from_moved))
            to_current.append(MM_PER_M * mean_nn_distance_m(goal, record.initial_object_cloud))
        own_a, other_a = np.array(own), np.array(other)
        print(json.dumps({
            "what": "checkpoint", "checkpoint": path.name, "demos": len(records),
            "own_hand_median_mm": round(float(np.median(own_a)), 3),
            "other_hand_median_mm": round(float(np.median(other_a)), 3),
            "own_hand_closer_share": round(float((own_a < other_a).mean()), 3),
            "prediction_change_median_mm": round(float(np.median(change)), 3),
            "other_tissue_median_mm": round(float(np.median(other_tissue)), 3),
            "own_tissue_closer_share": round(float((own_a < np.array(other_tissue)).mean()), 3),
            "tissue_change_median_mm": round(float(np.median(tissue_change)), 3),
            "goal_to_current_median_mm": round(float(np.median(to_current)), 3),
            **slope_summary(yaw_deg, np.array(lift), demonstrated)}), flush=True)
        LOGGER.info("%s done", path.name)


if __name__ == "__main__":
    main()
