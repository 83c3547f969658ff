"""How well the mean-goal baseline is fitted: its training Chamfer and test error against the fit.

    .venv/bin/python bench/mean_goal_fit.py --task hand_retraction \\
        --seeds-from models/checkpoints/hand_retraction_defgoalnet_100_0.json \\
        --fits 300:constant 1000:cosine 3000:cosine

The baseline (:class:`defgoal_sys.nets.baselines.MeanGoalBaseline`) is the point set with
the least average Chamfer distance to the training goals, found by Adam on minibatches of
32 goals. For each ``STEPS:SCHEDULE`` fit on the demos listed in ``--seeds-from`` (a
trained model's JSON, its ``train_seeds``) this prints one JSON line: the average training
Chamfer (sum of squared distances, normalised frame, units of the processor's scale
squared), the median test mean nearest-neighbour distance (mm) on ``data/<task>_test``,
and the fit's wall time (s). A fit is long enough when a longer one no longer lowers both.
"""

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.nets.baselines import MeanGoalBaseline
from defgoal_sys.nets.datasets import GoalDataset
from defgoal_sys.ops.chamfer import chamfer_distance

LOGGER = logging.getLogger("bench.mean_goal_fit")
MM_PER_M = 1000.0


def parse_fit(text: str) -> tuple[int, str]:
    """``"STEPS:SCHEDULE"`` -> ``(steps, schedule)``."""
    steps, _, schedule = text.partition(":")
    if not steps.isdigit() or schedule not in ("cosine", "constant"):
        raise argparse.ArgumentTypeError(f"expected STEPS:cosine or STEPS:constant, got {text!r}")
    return int(steps), schedule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="hand_retraction", choices=("retraction", "hand_retraction", "wrapping"))
    parser.add_argument("--seeds-from", type=Path, required=True, help="model JSON whose train_seeds are fitted on")
    parser.add_argument("--fits", type=parse_fit, nargs="+", default=[(300, "constant"), (3000, "cosine")])
    parser.add_argument("--num-points", type=int, default=512)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    seeds = json.loads(args.seeds_from.read_text())["train_seeds"]
    train = DemoDataset(Path("data") / f"{args.task}_train").goal_training_arrays(seeds, args.num_points)
    test_set = DemoDataset(Path("data") / f"{args.task}_test")
    test = test_set.goal_training_arrays(test_set.successful_seeds, args.num_points)
    goals = GoalDataset.from_arrays(train, args.num_points, "train").goal
    for steps, schedule in args.fits:
        start = time.perf_counter()
        baseline = MeanGoalBaseline.fit(train, iterations=steps, step_schedule=schedule)
        wall_s = time.perf_counter() - start
        with torch.no_grad():
            fitted = baseline.mean_goal_n.expand(len(goals), -1, -1)
            train_chamfer = float(chamfer_distance(fitted, goals).sum_sq_m2.mean())
            errors = [MM_PER_M * float(chamfer_distance(torch.from_numpy(baseline.predict(current, context)[None]),
                                                        torch.from_numpy(np.asarray(goal)[None])).mean_nn_m[0])
                      for current, context, goal in zip(test[BATCH_CURRENT], test[BATCH_CONTEXT], test[BATCH_GOAL],
                                                        strict=True)]
        print(json.dumps({"bench": "mean_goal_fit", "task": args.task, "train_demos": len(seeds),
                          "seeds_from": str(args.seeds_from), "steps": steps, "schedule": schedule,
                          "train_chamfer_normalised": train_chamfer, "test_median_mean_nn_mm": float(np.median(errors)),
                          "test_demos": len(errors), "wall_s": wall_s}), flush=True)


if __name__ == "__main__":
    main()
