"""Closed-loop servo precision on validation scenes, for choosing the stopping rules.

    .venv/bin/python bench/servo_stopping.py [--task retraction|hand_retraction] [--seeds 5000 5001 ...]
        [--grid small_step_m=0.006,0.002 stall_steps=8,4 ...] [--set key=value ...]
        [--servo learned|constant|final_pose|learned_then_final_pose] [--goal oracle|other] [--cache DIR]
        [--grasp model|demonstrator] [--grasp-selection argmax|weighted|region]

Validation scenes are training-range seeds (default 5000-5007), never the held-out test
configurations. For each seed the scripted demonstrator runs once (its final camera
cloud is the oracle goal; cached as ``DIR/<task>_<seed>.npy`` with ``--cache``), then the
learned loop (shipped checkpoints) servos to it once per setting of the grid of
``servo.*`` overrides. Prints one JSON line per episode (setting, seed, success %,
``final_to_goal_mean_nn_mm``, steps, termination reason) and one summary line per
setting (median and quartiles of the final mean NN distance to the goal, mm).
``--servo constant`` replaces DeformerNet by the training labels' mean action
(stored in the checkpoint by ``train servo``), the control baseline. Two diagnostics know
the scripted demonstrator's plan: ``--servo final_pose`` commands every tool tip straight
for the demonstrator's final tool tip from the start (bent only by the keep-out);
``--servo learned_then_final_pose`` runs DeformerNet until its step is small, then does
the same (the end-pose stage, ``control/end_pose.py``, told the demonstrated tips). They
measure how close a loop that ends at the demonstrated tool pose gets (they switch the
scenario's end-pose stage off; set ``servo.small_step_m`` low, e.g. 0.001, as the shipped
wrapping scenario does, so that the small-step rule does not stop them short of the pose).
The learned end-pose stage itself is a scenario setting (``servo.end_pose``, on in the
shipped wrapping scenario; ``--set servo.end_pose=false --set servo.small_step_m=0.006``
runs the wrapping loop as it was before it); each episode line carries its
``switched_at`` step and its targets' distance to the demonstrator's final tool tips,
``target_error_mm``. ``--goal other``
gives each seed the next seed's oracle goal (a wrong input: the distance is still measured
to the seed's own demonstrated shape, ``final_to_reference_mean_nn_mm``). ``--task
wrapping`` runs the bimanual loop (with the refinement stage where the scenario switches
it on). Seeds whose demonstrator diverges (no goal) are skipped with a warning.
``--grasp demonstrator`` grasps where the scripted demonstrator does (a diagnostic: how
much of the final distance the dense predictor's grasp error costs);
``--grasp-selection`` reads the dense predictor's probabilities with that mode instead of
its checkpoint's ``grasp_selection``. Each episode line carries ``p_grasp_W`` and the
grasps' distance to the demonstrator's, ``grasp_error_mm`` (per arm), and the last
commanded tool tips' distance to the demonstrator's final ones, ``final_tool_error_mm``.
"""

import argparse
import itertools
import json
import logging
import statistics
import sys
from pathlib import Path

import numpy as np
import yaml

from defgoal_sys.control.end_pose import EndPoseStage, load_end_pose_regressor
from defgoal_sys.control.jacobian_refinement import JacobianRefinedServo
from defgoal_sys.episode import run_learned_episode, run_scripted_episode
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.constant_action import ConstantActionPolicy
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.nets.dense_predictor import GRASP_MODES
from defgoal_sys.scenario import load_scenario, parse_overrides
from defgoal_sys.tasks.scenes import make_task_layout, plan_demonstration, sample_task_params

CHECKPOINTS = Path(__file__).resolve().parents[1] / "models" / "checkpoints"
LOGGER = logging.getLogger("bench.servo_stopping")


def _grid(items: list[str]) -> list[dict[str, float]]:
    """``key=v1,v2`` items -> the list of every combination (``servo.`` prefixed)."""
    axes = []
    for item in items:
        key, _, values = item.partition("=")
        axes.append([(f"servo.{key}", yaml.safe_load(v)) for v in values.split(",")])
    return [dict(combo) for combo in itertools.product(*axes)] if axes else [{}]


def _oracle(scenario, seed: int, cache: Path | None) -> np.ndarray:
    path = None if cache is None else cache / f"{scenario.task_name}_{seed}.npy"
    if path is not None and path.is_file():
        return np.load(path, allow_pickle=False)
    goal = run_scripted_episode(scenario, seed)[1].final_object_cloud
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, goal, allow_pickle=False)
    return goal


class _FixedGrasp:
    """A grasp selector that always answers the given ``(A, 3)`` points (m)."""

    def __init__(self, points_W: np.ndarray) -> None:
        self._points_W = np.array(points_W, float)

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray) -> np.ndarray:
        return self._points_W.copy()


class _SelectedGrasp:
    """The dense-predictor pipeline read with another selection mode."""

    def __init__(self, pipeline, mode: str) -> None:
        self._pipeline, self._mode = pipeline, mode

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray) -> np.ndarray:
        return self._pipeline.predict(current_W, goal_W, mode=self._mode)


class _StraightTo:
    """Commands every tool tip straight for its ``(A, 3)`` target (m): each call answers
    the target less the tool tip, with identity rotations."""

    def __init__(self, targets_W: np.ndarray) -> None:
        self._targets_W = np.asarray(targets_W, float)

    def predict(self, current_W: np.ndarray, goal_W: np.ndarray,
                p_manip_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (self._targets_W - np.asarray(p_manip_W, float),
                np.broadcast_to(np.eye(3), (len(self._targets_W), 3, 3)).copy())


class _KnownTips:
    """Stands in for the end-pose regressor with the demonstrator's ``(A, 3)`` final tool tips (m)."""

    def __init__(self, tips_W: np.ndarray) -> None:
        self._tips_W = np.asarray(tips_W, float)

    def predict(self, goal_W: np.ndarray, grasps_W: np.ndarray) -> np.ndarray:
        return self._tips_W.copy()


def _demonstrator_plan(scenario, seed: int):
    """The scripted demonstrator's plan on seed's scene (grasps ``(A, 3)``, paths ``(A, K, 3)``, m)."""
    return plan_demonstration(scenario, make_task_layout(scenario, sample_task_params(scenario, seed)))


def _demonstrator_grasp(scenario, seed: int) -> np.ndarray:
    """The scripted demonstrator's ``(A, 3)`` grasp points (m) on seed's scene."""
    return np.asarray(_demonstrator_plan(scenario, seed).grasp_points_W, float).reshape(-1, 3)


def _final_tool_error_mm(artifacts, final_demo_W: np.ndarray) -> list[float] | None:
    """Per arm, the last commanded tool tip's distance (mm) to the demonstrator's final one."""
    trajectories = artifacts.arm_tool_tip_trajectories_W or {"arm": artifacts.tool_tip_trajectory_W}
    last = [np.asarray(path, float)[-1] for path in trajectories.values() if len(path)]
    if len(last) != len(final_demo_W):
        return None
    return (1e3 * np.linalg.norm(np.array(last) - final_demo_W, axis=1)).round(3).tolist()


def _target_error_mm(targets_W, final_demo_W: np.ndarray) -> list[float] | None:
    """Per arm, an end-pose stage's target distance (mm) to the demonstrator's final tool tip."""
    if targets_W is None:
        return None
    return (1e3 * np.linalg.norm(np.asarray(targets_W, float) - final_demo_W, axis=1)).round(3).tolist()


def main(argv: list[str] | None = None) -> int:
    """Runs the grid and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=("retraction", "hand_retraction", "wrapping"), default="retraction")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(5000, 5008)))
    parser.add_argument("--grid", nargs="*", default=[], metavar="KEY=V1,V2")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE")
    parser.add_argument("--servo", choices=("learned", "constant", "final_pose", "learned_then_final_pose"),
                        default="learned", help="final_pose, learned_then_final_pose: diagnostics that know the "
                        "demonstrator's plan")
    parser.add_argument("--goal", choices=("oracle", "other"), default="oracle",
                        help="other: each seed gets the next seed's demonstrated goal (a wrong input)")
    parser.add_argument("--refine", action="store_true",
                        help="wrap the servo in the centroid-Jacobian refinement stage")
    parser.add_argument("--switch-distance", type=float, default=0.012,
                        help="--refine: goal mean-NN distance (m) below which it refines")
    parser.add_argument("--gain", type=float, default=0.7, help="--refine: share of the centroid error per step")
    parser.add_argument("--cache", type=Path, default=None, help="folder for the demonstrators' goals")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINTS, help="checkpoint folder")
    parser.add_argument("--grasp", choices=("model", "demonstrator"), default="model",
                        help="demonstrator: grasp where the scripted demonstrator does (a diagnostic)")
    parser.add_argument("--grasp-selection", choices=GRASP_MODES, default=None,
                        help="read the dense predictor with this mode (default: its checkpoint's)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = parse_overrides(args.overrides or [])
    if args.servo in ("final_pose", "learned_then_final_pose"):
        # They stand in for the end-pose stage (told the demonstrated tips): the scenario's own stage stays off.
        base["servo.end_pose"] = False
    pipelines = load_pipelines(args.task, args.checkpoints)
    servo = pipelines["action"]
    if args.servo == "constant":
        _, _, extra = load_checkpoint(args.checkpoints / f"{args.task}_deformernet.pt", "deformernet")
        servo = ConstantActionPolicy.from_checkpoint_extra(extra)
        if servo is None:
            parser.error(f"{args.task}_deformernet.pt stores no label mean action (retrain it with train servo)")
    scenario = load_scenario(task=args.task, overrides=base)
    goals = {seed: _oracle(scenario, seed, args.cache) for seed in args.seeds}
    for seed in [seed for seed, goal in goals.items() if len(goal) == 0]:
        LOGGER.warning("seed %d: the demonstrator diverged (no goal); skipped", seed)
        del goals[seed]
    args.seeds = [seed for seed in args.seeds if seed in goals]
    given = (goals if args.goal == "oracle"
             else {seed: goals[args.seeds[(i + 1) % len(args.seeds)]] for i, seed in enumerate(args.seeds)})
    for setting in _grid(args.grid):
        distances = []
        scenario = load_scenario(task=args.task, overrides={**base, **setting})
        end_pose = load_end_pose_regressor(scenario.servo, args.checkpoints)
        for seed in args.seeds:
            policy = servo
            path = np.asarray(_demonstrator_plan(scenario, seed).waypoints_W, float)
            if args.servo == "final_pose":
                policy = _StraightTo(path[:, -1])
            elif args.servo == "learned_then_final_pose":
                policy = EndPoseStage(servo, _KnownTips(path[:, -1]))
            if args.refine:
                policy = JacobianRefinedServo(policy, switch_distance_m=args.switch_distance, gain=args.gain)
            demonstrated = _demonstrator_grasp(scenario, seed)
            selector = pipelines["grasp_point"]
            if args.grasp == "demonstrator":
                selector = _FixedGrasp(demonstrated)
            elif args.grasp_selection is not None:
                selector = _SelectedGrasp(selector, args.grasp_selection)
            final_demo = np.asarray(_demonstrator_plan(scenario, seed).waypoints_W, float)[:, -1]
            result, artifacts, _ = run_learned_episode(
                scenario, seed, goal_predictor=pipelines["goal"], servo=policy,
                grasp_selector=selector, oracle_goal_W=given[seed], reference_goal_W=goals[seed],
                end_pose_regressor=end_pose)
            row = json.loads(result.to_json())
            grasp = row.get("p_grasp_W")
            grasp = np.reshape(list(grasp.values()) if isinstance(grasp, dict) else grasp, (-1, 3))
            line = {"what": "episode", "servo": args.servo, "goal": args.goal, "refine": args.refine,
                    "grasp": args.grasp, "grasp_selection": args.grasp_selection,
                    "p_grasp_W": grasp.tolist(),
                    "grasp_error_mm": (1e3 * np.linalg.norm(grasp - demonstrated, axis=1)).round(3).tolist(),
                    "final_tool_error_mm": _final_tool_error_mm(artifacts, final_demo),
                    "switched_at": row.get("end_pose_switched_at", getattr(policy, "switched_at", None)),
                    "target_error_mm": _target_error_mm(row.get("end_pose_targets_W", getattr(policy, "targets_W", None)),
                                                        final_demo),
                    "setting": setting, "seed": seed,
                    "refined_steps": row.get("refined_steps", getattr(policy, "refined_steps", 0)),
                    "success_percentage": row["success_percentage"], "diverged": row["diverged"],
                    "final_to_goal_mean_nn_mm": row.get("final_to_goal_mean_nn_mm"),
                    "final_to_reference_mean_nn_mm": row.get("final_to_reference_mean_nn_mm"),
                    "steps": row.get("steps"), "reason": row.get("reason"),
                    "max_tissue_vertex_speed_m_s": row.get("max_tissue_vertex_speed_m_s"),
                    "max_tissue_vertex_speed_any_step_m_s": row.get("max_tissue_vertex_speed_any_step_m_s"),
                    "plant_steps_over_speed_bound": row.get("plant_steps_over_speed_bound"),
                    "held_steps": row.get("held_steps"),
                    "wall_time_s": row["wall_time_s"]}
            print(json.dumps(line), flush=True)
            if line["final_to_reference_mean_nn_mm"] is not None and not row["diverged"]:
                distances.append(line["final_to_reference_mean_nn_mm"])
        quartiles = statistics.quantiles(distances, n=4) if len(distances) > 1 else [float("nan")] * 3
        print(json.dumps({"what": "summary", "servo": args.servo, "goal": args.goal, "refine": args.refine,
                          "grasp": args.grasp, "grasp_selection": args.grasp_selection,
                          "setting": setting, "episodes": len(args.seeds), "finished": len(distances),
                          "median_final_to_reference_mean_nn_mm": quartiles[1],
                          "q25_mm": quartiles[0], "q75_mm": quartiles[2]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
