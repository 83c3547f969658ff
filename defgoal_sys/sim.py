"""Run one episode: ``python -m defgoal_sys.sim retraction [--policy scripted] [--seed 7] [--json]``.

Logs go to stderr; with ``--json`` the last line on stdout is the episode's JSON object
(``task``, ``policy``, ``seed``, ``success_percentage``, ``sim_time_s``, ``wall_time_s``,
``n_tetrahedra``, ``diverged``, ``reason``, ...; ``wrapping`` adds ``coverage_percentage``;
whenever there is a goal (learned policies, or ``--goal PATH``) ``final_to_goal_mean_nn_mm``,
the final camera cloud's symmetric mean nearest-neighbour distance to it, null when that
cloud is empty). ``--goal PATH`` servos to a saved (N, 3) float32 ``.npy`` cloud instead of
DefGoalNet's prediction; ``--save-clouds DIR`` writes the episode's initial, context, final
(and goal) clouds there. Exit status: 0 when the episode ran (successful or not, diverged
or not), 2 on bad arguments (a bad ``--goal`` file included), an invalid scenario or a
policy that cannot run. ``wrapping`` runs the bimanual learned loop by default
(``models/checkpoints/wrapping_*.pt``; when they are missing it exits 2 naming them and
the commands that make them), ``--policy scripted`` the bimanual demonstrator.
"""

import argparse
import contextlib
import importlib
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from defgoal_sys.scenario import HandRetractionTask, ScenarioError, WrappingTask, load_scenario, parse_overrides
from defgoal_sys.tasks.registry import TASK_NAMES

LOGGER = logging.getLogger("defgoal_sys.sim")
POLICIES = ("learned", "scripted", "zenoh")
# ``--goal`` keywords; any other value is the path of an .npy goal cloud.
GOAL_KEYWORDS = ("predicted", "oracle")
# ``--save-clouds`` file names (each (N, 3) float32, world metres).
CLOUD_FILES = {"initial": "initial.npy", "context": "context.npy", "final": "final.npy", "goal": "goal.npy"}
# Tasks whose default policy is the learned one even without checkpoints (a missing
# checkpoint is an error, not a silent fall-back to the demonstrator).
LEARNED_DEFAULT_TASKS = ("wrapping",)
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "models" / "checkpoints"
# ``--policy zenoh``: the context manager that yields the task's (goal, action, grasp) remote
# models. Named, not imported: the transport depends on the core, never the reverse.
REMOTE_MODELS = "defgoal_sys.services.client:remote_models"


def shipped_checkpoints_exist(task: str, checkpoint_dir: Path = CHECKPOINT_DIR) -> bool:
    """Whether the learned pipeline's three checkpoints are present for ``task``."""
    from defgoal_sys.constants import SERVICES
    from defgoal_sys.nets.pipelines import checkpoint_path

    return all(checkpoint_path(task, service, checkpoint_dir).is_file() for service in SERVICES)


def missing_checkpoints(task: str, checkpoint_dir: Path = CHECKPOINT_DIR) -> list[Path]:
    """The learned pipeline's checkpoints of ``task`` that are not in ``checkpoint_dir``."""
    from defgoal_sys.constants import SERVICES
    from defgoal_sys.nets.pipelines import checkpoint_path

    return [path for path in (checkpoint_path(task, service, checkpoint_dir) for service in SERVICES)
            if not path.is_file()]


# Fits the wrapping end-pose stage's regressor (servo.end_pose) on the wrapping demos.
END_POSE_COMMAND = ".venv/bin/python -m defgoal_sys.control.end_pose --data data/wrapping_train"


def wrapping_checkpoint_commands(checkpoint_dir: Path = CHECKPOINT_DIR) -> list[str]:
    """The commands that make the wrapping task's three checkpoints and the end-pose
    regressor (data, then training)."""
    python = ".venv/bin/python -m defgoal_sys"
    out = Path(checkpoint_dir)
    return [
        f"{python}.collect wrapping --demos 100 --out data/wrapping_train --workers 2",
        f"{python}.collect servo --scenario diagrams/wrapping.yaml --demos 100 --out data/wrapping_servo_train "
        "--workers 2",
        f"{python}.train goal --data data/wrapping_train --demos 100 --out {out / 'wrapping_defgoalnet.pt'}",
        f"{python}.train servo --data data/wrapping_servo_train --out {out / 'wrapping_deformernet.pt'}",
        f"{python}.train grasp --data data/wrapping_train --demos 100 --out {out / 'wrapping_dense_predictor.pt'}",
        f"{END_POSE_COMMAND} --train 80 --out {out / 'wrapping_end_pose.npz'}",
    ]


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.sim", description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=TASK_NAMES, help="task to run")
    parser.add_argument("--policy", choices=POLICIES, default=None,
                        help="who drives the PSM: the learned pipeline from the shipped checkpoints "
                             "(default when they exist), the scripted demonstrator, or the learned "
                             "pipeline served over Zenoh")
    parser.add_argument("--goal", default="predicted", metavar="{predicted,oracle,PATH}",
                        help="learned policies: DefGoalNet's goal (default), the demonstrator's real "
                             "final shape of this scene (oracle: separates goal error from control "
                             "error), or PATH, an .npy (N, 3) float32 goal cloud in world metres (e.g. "
                             "a --save-clouds final.npy); with --policy scripted a PATH goal is only "
                             "measured against (final_to_goal_mean_nn_mm)")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINT_DIR, help="checkpoint folder")
    parser.add_argument("--zenoh-config", default=None, help="--policy zenoh: client json5 config")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="--policy zenoh: endpoint to connect to (e.g. tcp/127.0.0.1:7447)")
    parser.add_argument("--zenoh-timeout", type=float, default=10.0,
                        help="--policy zenoh: seconds to wait for each reply (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    parser.add_argument("--scenario", default=None, help="scenario YAML (default: diagrams/<task>.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                        help="override a scenario key, e.g. --set tissue.divisions=[6,5,1]")
    parser.add_argument("--save-clouds", type=Path, default=None, metavar="DIR",
                        help="write initial.npy, context.npy, final.npy (and goal.npy when there is a "
                             "goal) into DIR, created if missing: (N, 3) float32 world metres; "
                             "final.npy is (0, 3) when the episode diverged")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line last")
    parser.add_argument("--meshcat", action="store_true", help="serve a live MeshCat view on 127.0.0.1")
    parser.add_argument("--meshcat-port", type=int, default=7000, help="first MeshCat port to try")
    parser.add_argument("--meshcat-wait", action="store_true",
                        help="keep the MeshCat server up after the episode until Ctrl-C (implies --meshcat)")
    parser.add_argument("--record", type=Path, default=None, metavar="FILE.html",
                        help="write a self-contained MeshCat HTML replaying the episode, tissue "
                             "deformation included (implies a MeshCat server on 127.0.0.1)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def _make_meshcat(port: int):
    from defgoal_sys.visualization import make_meshcat

    meshcat = make_meshcat(port)  # 127.0.0.1 only; tries the following ports when taken
    print(f"MeshCat: {meshcat.web_url()}", file=sys.stderr, flush=True)
    return meshcat


def _finish_meshcat(args, meshcat, recording, result) -> None:
    """Writes the ``--record`` HTML (its path goes into the JSON) and honours ``--meshcat-wait``."""
    if recording is not None:
        summary = recording.finish(args.record)
        result.extra["recording_html"] = str(summary.path)
        print(f"MeshCat recording: {summary.path} ({summary.size_bytes / 1e6:.2f} MB, "
              f"{summary.frames.get('tissue', 0)} tissue frames)", file=sys.stderr, flush=True)
    if args.json:
        print(result.to_json(), flush=True)
    if args.meshcat_wait and meshcat is not None:
        import signal
        import threading

        # Explicit handlers: a process started in the background may inherit SIGINT as
        # ignored, and SIGTERM should end the wait cleanly too.
        stop = threading.Event()
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        print(f"MeshCat: {meshcat.web_url()} (serving until Ctrl-C)", file=sys.stderr, flush=True)
        try:
            while not stop.wait(1.0):
                pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        LOGGER.info("MeshCat: stopped")


class PolicyUnavailable(RuntimeError):
    """The requested policy cannot run (missing checkpoints, no Zenoh service)."""


class BadArgument(ValueError):
    """A command-line value that cannot be used (a bad ``--goal`` file, ``--save-clouds`` target)."""


def load_goal_file(goal: str) -> np.ndarray | None:
    """The ``--goal PATH`` cloud, (N, 3) float32 world metres; None for ``predicted``/``oracle``.

    Raises:
        BadArgument: Naming the file and its problem (missing, not ``.npy``, unreadable,
            an object array, not float32 (N, 3), no points, NaN/inf).
    """
    from defgoal_sys.data.cloud_files import NPY_SUFFIX, CloudFileError, read_npy_cloud

    if goal in GOAL_KEYWORDS:
        return None
    try:
        return read_npy_cloud(goal, np.float32)
    except CloudFileError as error:
        hint = ("" if Path(goal).suffix.lower() == NPY_SUFFIX
                else f" (--goal takes {', '.join(GOAL_KEYWORDS)} or an .npy file)")
        raise BadArgument(f"--goal {error}{hint}") from error


def prepare_clouds_dir(directory: Path | None) -> None:
    """Creates the ``--save-clouds`` folder (and its parents) if missing.

    Raises:
        BadArgument: If it is an existing file, or cannot be created.
    """
    if directory is None:
        return
    if directory.exists() and not directory.is_dir():
        raise BadArgument(f"--save-clouds {directory}: expected a folder, got an existing file")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise BadArgument(f"--save-clouds {directory}: cannot create the folder: {error.strerror or error}") from error


def save_clouds(directory: Path, artifacts, goal_W: np.ndarray | None) -> None:
    """Writes the episode's clouds into ``directory`` (see :data:`CLOUD_FILES`).

    Args:
        directory: An existing folder.
        artifacts: The episode's :class:`defgoal_sys.episode.EpisodeArtifacts`.
        goal_W: The goal cloud, or None (no ``goal.npy``).

    Raises:
        OSError: If a file cannot be written.
    """
    clouds = {"initial": artifacts.initial_object_cloud, "context": artifacts.context_cloud,
              "final": artifacts.final_object_cloud, "goal": goal_W}
    for name, cloud in clouds.items():
        if cloud is not None:
            np.save(directory / CLOUD_FILES[name], np.asarray(cloud, np.float32), allow_pickle=False)


def _run(args, scenario, policy: str, meshcat, progress, goal_file_W: np.ndarray | None):
    """Runs the episode -> ``(result, artifacts)``; ``goal_file_W``: the ``--goal PATH`` cloud or None."""
    from defgoal_sys.episode import run_learned_retraction, run_scripted_retraction

    if isinstance(scenario.task, WrappingTask):
        return _run_wrapping(args, scenario, policy, meshcat, progress, goal_file_W)
    if policy == "scripted":
        return run_scripted_retraction(scenario, args.seed, meshcat=meshcat, progress=progress)[:2]
    oracle, reference = goal_file_W, None
    # The hand task's success is measured against the demonstrated goal of the scene.
    if args.goal == "oracle" or isinstance(scenario.task, HandRetractionTask):
        LOGGER.info("running the demonstrator on seed %d first (its final shape: %s)", args.seed,
                    "the oracle goal" if args.goal == "oracle" else "the demonstrated goal")
        reference = run_scripted_retraction(scenario, args.seed)[1].final_object_cloud
        oracle = reference if args.goal == "oracle" else oracle
    goal_source = None if goal_file_W is None else "file"
    if policy == "learned":
        pipelines = _load_learned(args)
        return run_learned_retraction(
            scenario, args.seed, goal_predictor=pipelines["goal"], servo=pipelines["action"],
            grasp_selector=pipelines["grasp_point"], oracle_goal_W=oracle, goal_source=goal_source,
            reference_goal_W=reference, meshcat=meshcat, progress=progress)[:2]
    return _run_over_zenoh(args, lambda goal, servo, grasp: run_learned_retraction(
        scenario, args.seed, goal_predictor=goal, servo=servo, grasp_selector=grasp, policy_name="zenoh",
        oracle_goal_W=oracle, goal_source=goal_source, reference_goal_W=reference, meshcat=meshcat,
        progress=progress)[:2])


def _load_learned(args):
    """The task's goal, action and grasp-point pipelines from ``args.checkpoints``."""
    from defgoal_sys.nets.errors import CheckpointError
    from defgoal_sys.nets.pipelines import ModelLoadError, load_pipelines

    try:
        return load_pipelines(args.task, args.checkpoints)
    except (CheckpointError, ModelLoadError) as error:
        raise PolicyUnavailable(f"cannot load the learned pipeline: {error}") from error


def _run_over_zenoh(args, run_episode_fn):
    """Runs ``run_episode_fn(goal_client, action_client, grasp_client)`` against the task's services.

    Raises:
        PolicyUnavailable: If the services are not reachable or fail before the loop starts.
    """
    from defgoal_sys.models import ModelCallError

    module_name, function_name = REMOTE_MODELS.split(":")
    remote_models = getattr(importlib.import_module(module_name), function_name)
    with contextlib.ExitStack() as stack:
        try:
            clients = stack.enter_context(remote_models(
                args.task, config_file=args.zenoh_config, connect=args.zenoh_connect, timeout=args.zenoh_timeout))
        except ModelCallError as error:
            raise PolicyUnavailable(f"Zenoh services for {args.task!r} not reachable: {error}") from error
        try:
            return run_episode_fn(*clients)
        except ModelCallError as error:  # Before the loop starts (sensing, goal, grasp).
            raise PolicyUnavailable(f"Zenoh service failed: {error}") from error


def _load_end_pose(args, scenario):
    """The end-pose stage's regressor from ``args.checkpoints`` (``None`` while
    ``servo.end_pose`` is off).

    Raises:
        PolicyUnavailable: If the file is missing or not a regressor file.
    """
    from defgoal_sys.control.end_pose import EndPoseError, load_end_pose_regressor

    try:
        return load_end_pose_regressor(scenario.servo, args.checkpoints)
    except EndPoseError as error:
        raise PolicyUnavailable(f"servo.end_pose_model: {error}; fit it with:\n  {END_POSE_COMMAND} --out PATH\n"
                                "(or --set servo.end_pose=false)") from error


def _run_wrapping(args, scenario, policy: str, meshcat, progress, goal_file_W: np.ndarray | None):
    """``sim wrapping``: the bimanual demonstrator, or the bimanual learned loop (local or Zenoh)
    -> ``(result, artifacts)``."""
    from defgoal_sys.episode import run_learned_wrapping, run_scripted_wrapping

    if policy == "scripted":
        return run_scripted_wrapping(scenario, args.seed, meshcat=meshcat, progress=progress)[:2]
    oracle = goal_file_W
    goal_source = None if goal_file_W is None else "file"
    if args.goal == "oracle":
        LOGGER.info("running the demonstrator on seed %d first (its final shape: the oracle goal)", args.seed)
        oracle = run_scripted_wrapping(scenario, args.seed)[1].final_object_cloud
        if len(oracle) == 0:
            raise PolicyUnavailable(f"--goal oracle: the demonstrator's final cloud of seed {args.seed} is empty "
                                    "(hidden from the camera): no oracle goal")
    if policy == "learned":
        missing = missing_checkpoints(args.task, args.checkpoints)
        if missing:
            commands = "\n  ".join(wrapping_checkpoint_commands(args.checkpoints))
            raise PolicyUnavailable(
                f"the learned wrapping loop needs 3 checkpoints, missing {len(missing)}: "
                f"{', '.join(str(path) for path in missing)}; make them with:\n  {commands}\n"
                "(or run the demonstrator: --policy scripted)")
        end_pose = _load_end_pose(args, scenario)
        pipelines = _load_learned(args)
        try:
            return run_learned_wrapping(
                scenario, args.seed, goal_predictor=pipelines["goal"], servo=pipelines["action"],
                grasp_selector=pipelines["grasp_point"], oracle_goal_W=oracle, goal_source=goal_source,
                meshcat=meshcat, progress=progress, end_pose_regressor=end_pose)[:2]
        except ValueError as error:  # E.g. a 1-arm checkpoint under a wrapping_*.pt name.
            raise PolicyUnavailable(f"the learned wrapping loop cannot run: {error}") from error
    end_pose = _load_end_pose(args, scenario)
    return _run_over_zenoh(args, lambda goal, servo, grasp: run_learned_wrapping(
        scenario, args.seed, goal_predictor=goal, servo=servo, grasp_selector=grasp, policy_name="zenoh",
        oracle_goal_W=oracle, goal_source=goal_source, meshcat=meshcat, progress=progress,
        end_pose_regressor=end_pose)[:2])


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        scenario = load_scenario(args.scenario, task=args.task, overrides=parse_overrides(args.overrides or []))
    except ScenarioError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.record is not None and args.record.suffix.lower() not in (".html", ".htm"):
        print(f"error: --record expects a FILE.html path, got {str(args.record)!r}", file=sys.stderr)
        return 2
    try:
        goal_file_W = load_goal_file(args.goal)
        prepare_clouds_dir(args.save_clouds)
    except BadArgument as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    policy = args.policy or ("learned" if args.task in LEARNED_DEFAULT_TASKS
                             or shipped_checkpoints_exist(args.task, args.checkpoints) else "scripted")
    if args.policy is None and policy == "scripted":
        LOGGER.warning("no trained checkpoints in %s: running the scripted demonstrator", args.checkpoints)
    meshcat = _make_meshcat(args.meshcat_port) if (args.meshcat or args.meshcat_wait or args.record) else None
    recording = None
    if args.record is not None:
        from defgoal_sys.visualization import start_episode_recording

        recording = start_episode_recording(meshcat)
    bar = None if args.no_progress else tqdm(desc=f"{args.task} seed {args.seed}", unit="step", file=sys.stderr)

    def progress(step: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(step + 1 - bar.n)

    try:
        result, artifacts = _run(args, scenario, policy, meshcat, progress, goal_file_W)
    except PolicyUnavailable as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    finally:
        if bar is not None:
            bar.close()
    goal_W = goal_file_W if policy == "scripted" else artifacts.goal_cloud_W
    if goal_file_W is not None:
        result.extra["goal_file"] = args.goal
        if policy == "scripted":  # The learned loops report their own goal's distance.
            from defgoal_sys.episode import report_final_to_goal

            result.extra["goal_source"] = "file"
            report_final_to_goal(result, artifacts.final_object_cloud, goal_file_W)
    if args.save_clouds is not None:
        try:
            save_clouds(args.save_clouds, artifacts, goal_W)
        except OSError as error:
            print(f"error: --save-clouds {args.save_clouds}: cannot write the clouds: {error.strerror or error}",
                  file=sys.stderr)
            return 2
        result.extra["clouds_dir"] = str(args.save_clouds)
    if isinstance(scenario.task, WrappingTask):
        LOGGER.info("seed %d: coverage %.1f%%, %s, sim %.2f s in %.2f s wall", result.seed,
                    result.success_percentage, result.reason, result.sim_time_s, result.wall_time_s)
    else:
        LOGGER.info("seed %d: success %.1f%% (mesh), %.1f%% (cloud), %s, sim %.2f s in %.2f s wall",
                    result.seed, result.success_percentage, result.success_percentage_cloud, result.reason,
                    result.sim_time_s, result.wall_time_s)
    _finish_meshcat(args, meshcat, recording, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
