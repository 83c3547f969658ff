"""Run one episode: ``python -m defgoal_sys.sim retraction [--policy scripted] [--seed 7] [--json]``.

Logs go to stderr; with ``--json`` the last line on stdout is the episode's JSON object
(``task``, ``policy``, ``seed``, ``success_percentage``, ``sim_time_s``, ``wall_time_s``,
``n_tetrahedra``, ``diverged``, ``reason``, ...). Exit status: 0 when the episode ran
(successful or not, diverged or not), 2 on bad arguments or an invalid scenario.
"""

import argparse
import logging
import sys

from tqdm import tqdm

from defgoal_sys.scenario import ScenarioError, load_scenario, parse_overrides

LOGGER = logging.getLogger("defgoal_sys.sim")
POLICIES = ("scripted",)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.sim", description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=("retraction",), help="task to run")
    parser.add_argument("--policy", choices=POLICIES, default="scripted",
                        help="who drives the PSM (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    parser.add_argument("--scenario", default=None, help="scenario YAML (default: diagrams/<task>.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                        help="override a scenario key, e.g. --set tissue.divisions=[6,5,1]")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line last")
    parser.add_argument("--meshcat", action="store_true", help="serve a live MeshCat view on 127.0.0.1")
    parser.add_argument("--meshcat-port", type=int, default=7000, help="first MeshCat port to try")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def _make_meshcat(port: int):
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = "127.0.0.1"
    params.port = port
    meshcat = Meshcat(params)
    LOGGER.info("MeshCat: %s", meshcat.web_url())
    print(f"MeshCat: {meshcat.web_url()}", file=sys.stderr, flush=True)
    return meshcat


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
    from defgoal_sys.episode import run_scripted_retraction

    meshcat = _make_meshcat(args.meshcat_port) if args.meshcat else None
    bar = None if args.no_progress else tqdm(desc=f"{args.task} seed {args.seed}", unit="step", file=sys.stderr)

    def progress(step: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(step + 1 - bar.n)

    try:
        result, _, _ = run_scripted_retraction(scenario, args.seed, meshcat=meshcat, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    LOGGER.info("seed %d: success %.1f%% (mesh), %.1f%% (cloud), %s, sim %.2f s in %.2f s wall",
                result.seed, result.success_percentage, result.success_percentage_cloud, result.reason,
                result.sim_time_s, result.wall_time_s)
    if args.json:
        print(result.to_json(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
