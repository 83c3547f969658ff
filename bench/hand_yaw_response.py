"""Does a hand-task DefGoalNet follow the hand? Its goal's response to the hand's yaw.

    .venv/bin/python bench/hand_yaw_response.py CHECKPOINT.pt [CHECKPOINT.pt ...] [--seeds 1 2 3 4 5 6]

For each scene seed the hand is set to -20 deg and to +20 deg (lateral offset 0, tissue
yaw 0, coarse tissue mesh), both scenes are rendered as in the learned loop's sensing
pass, and every checkpoint predicts a goal from the rendered clouds. The response is how
much higher the predicted goal's -x half (tissue frame) lies than its +x half with the hand
at +20 deg, minus the same with the hand at -20 deg, in mm: the demonstrator lifts the side
the hand turns towards, so a model that reads the hand gives a positive response of a few
mm, and a context-blind model (e.g. the mean goal) about 0. Prints one JSON line per
(checkpoint, seed) and one summary line per checkpoint (median, min, max, and how many
seeds exceed 2 mm, the threshold of ``tests/tasks/test_hand_retraction.py``).
"""

import argparse
import json
import logging
import statistics
import tempfile
from pathlib import Path

import numpy as np

from defgoal_sys.episode import sense_initial_clouds
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.scenario import load_scenario
from defgoal_sys.tasks.hand_retraction import make_hand_retraction_layout, sample_hand_retraction_params, side_lift_m

YAWS_DEG = (-20.0, 20.0)
RESPONSE_THRESHOLD_MM = 2.0
LOGGER = logging.getLogger("bench.hand_yaw_response")


def scene_overrides(yaw_deg: float) -> dict:
    """Scenario overrides of a scene with the hand at ``yaw_deg`` (coarse mesh)."""
    return {"tissue.divisions": [6, 5, 1], "task.hand_scene.yaw_deg": {"min": yaw_deg, "max": yaw_deg},
            "task.hand_scene.lateral_fraction": {"min": 0.0, "max": 0.0}, "tissue.yaw_deg": {"min": 0.0, "max": 0.0}}


def main() -> None:
    """Runs the probe; see the module docstring."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="hand-task DefGoalNet checkpoints")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5, 6], help="scene seeds")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    pipelines = {path: GoalPredictorPipeline.from_checkpoint(path) for path in args.checkpoints}
    responses = {path: [] for path in args.checkpoints}
    with tempfile.TemporaryDirectory() as workdir:
        for seed in args.seeds:
            lifts = {path: {} for path in args.checkpoints}
            for yaw in YAWS_DEG:
                scenario = load_scenario(task="hand_retraction", overrides=scene_overrides(yaw))
                layout = make_hand_retraction_layout(scenario, sample_hand_retraction_params(scenario, seed))
                current, context = sense_initial_clouds(scenario, layout, Path(workdir) / f"{seed}_{yaw:+.0f}")
                for path, pipeline in pipelines.items():
                    lifts[path][yaw] = side_lift_m(pipeline.predict(current, context), layout)
            for path in args.checkpoints:
                response_mm = 1e3 * (lifts[path][YAWS_DEG[1]] - lifts[path][YAWS_DEG[0]])
                responses[path].append(response_mm)
                print(json.dumps({"what": "scene", "checkpoint": path.name, "seed": seed,
                                  "response_mm": round(response_mm, 3)}), flush=True)
    for path, values in responses.items():
        print(json.dumps({"what": "summary", "checkpoint": path.name, "seeds": args.seeds,
                          "median_response_mm": round(statistics.median(values), 3),
                          "min_response_mm": round(min(values), 3), "max_response_mm": round(max(values), 3),
                          "above_threshold": sum(v > RESPONSE_THRESHOLD_MM for v in values),
                          "threshold_mm": RESPONSE_THRESHOLD_MM}), flush=True)


if __name__ == "__main__":
    main()
