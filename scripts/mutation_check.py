"""Checks that the physics tests catch physics mutations of the retraction scenario.

For each mutation (Young's modulus x100, modulus /100, gravity off, anchor removed) a
mutated copy of ``diagrams/retraction.yaml`` is written to a temporary directory and the
chosen tests are run on it: the environment variable ``DEFGOAL_SYS_RETRACTION_SCENARIO``
names the copy, and the tests that read it (``tests/scene/test_tissue_physics.py``) load
it instead of ``diagrams/retraction.yaml``. Tests that do not read the variable always
see the unmutated file, so they cannot catch anything here.

The unmutated file is run first: if the tests fail on it, no mutation result means
anything, and the exit status is 1.

Output (stdout): one JSON line per mutation, ``{"mutation", "caught", "failed_tests",
"pytest_exit_code"}``, then a summary line ``{"summary": {...}}``. Progress goes to stderr.
Exit status 0 when every mutation is caught, else 1.

Usage (from the repository root)::

    .venv/bin/python scripts/mutation_check.py
    .venv/bin/python scripts/mutation_check.py --mutation gravity_off tests/scene/test_tissue_physics.py
"""

import argparse
import copy
import json
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from defgoal_sys.scenario import dump_scenario_tree, parse_scenario_tree

REPO_ROOT = Path(__file__).resolve().parent.parent
SCENARIO_ENV = "DEFGOAL_SYS_RETRACTION_SCENARIO"
DEFAULT_SCENARIO = REPO_ROOT / "diagrams" / "retraction.yaml"
DEFAULT_TESTS = ["tests/scene/test_tissue_physics.py"]
_LOGGER = logging.getLogger("mutation_check")
_FAILED_LINE = re.compile(r"^(?:FAILED|ERROR) (\S+)")


def _scale_modulus(factor: float) -> Callable[[dict], None]:
    def mutate(tree: dict) -> None:
        tree["tissue"]["youngs_modulus_pa"] = float(tree["tissue"]["youngs_modulus_pa"]) * factor

    return mutate


def _gravity_off(tree: dict) -> None:
    tree["gravity_m_s2"] = [0.0, 0.0, 0.0]


def _anchor_removed(tree: dict) -> None:
    tree["tissue"]["anchor"] = "none"


MUTATIONS: dict[str, Callable[[dict], None]] = {
    "modulus_x100": _scale_modulus(100.0),
    "modulus_div100": _scale_modulus(0.01),
    "gravity_off": _gravity_off,
    "anchor_removed": _anchor_removed,
}


def run_tests(scenario_path: Path, test_paths: list[str], timeout_s: float) -> tuple[int, list[str]]:
    """Runs pytest on ``test_paths`` with the scenario variable set to ``scenario_path``.

    Returns:
        ``(pytest exit code, node ids of the failed or erroring tests)``.
    """
    env = {**os.environ, SCENARIO_ENV: str(scenario_path)}
    command = [sys.executable, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider", *test_paths]
    completed = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                               timeout=timeout_s, check=False)
    failed = [match.group(1) for line in completed.stdout.splitlines() if (match := _FAILED_LINE.match(line))]
    if completed.returncode not in (0, 1):
        _LOGGER.warning("pytest exited with %d:\n%s", completed.returncode,
                        (completed.stdout + completed.stderr)[-3000:])
    return completed.returncode, failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("tests", nargs="*", default=DEFAULT_TESTS,
                        help=f"pytest paths or node ids (default: {' '.join(DEFAULT_TESTS)})")
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO,
                        help="the scenario file to mutate (default: diagrams/retraction.yaml)")
    parser.add_argument("--mutation", action="append", choices=sorted(MUTATIONS),
                        help="run only this mutation (repeatable; default: all)")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="limit per pytest run, seconds")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    tree = parse_scenario_tree(args.scenario.read_text())
    names = args.mutation or list(MUTATIONS)
    start = time.monotonic()
    _LOGGER.info("baseline: %s on %s", " ".join(args.tests), args.scenario)
    baseline_code, baseline_failed = run_tests(args.scenario.resolve(), args.tests, args.timeout_s)
    baseline_passed = baseline_code == 0
    if not baseline_passed:
        _LOGGER.error("the tests fail on the unmutated scenario (exit %d): %s", baseline_code, baseline_failed)
    caught = []
    with tempfile.TemporaryDirectory(prefix="mutation_check_") as directory:
        for name in names:
            mutated = copy.deepcopy(tree)
            MUTATIONS[name](mutated)
            path = Path(directory) / f"retraction_{name}.yaml"
            path.write_text(dump_scenario_tree(mutated))
            _LOGGER.info("mutation %s: %s", name, path)
            code, failed = run_tests(path, args.tests, args.timeout_s)
            # Exit code 1 = some tests failed; others (collection error, no tests) catch nothing.
            is_caught = code == 1 and bool(failed)
            caught.append(is_caught)
            print(json.dumps({"mutation": name, "caught": is_caught, "failed_tests": failed,
                              "pytest_exit_code": code}), flush=True)
    summary = {"mutations": len(names), "caught": sum(caught),
               "not_caught": [name for name, hit in zip(names, caught) if not hit],
               "baseline_passed": baseline_passed, "tests": args.tests,
               "wall_time_s": round(time.monotonic() - start, 1)}
    print(json.dumps({"summary": summary}), flush=True)
    return 0 if baseline_passed and all(caught) else 1


if __name__ == "__main__":
    sys.exit(main())
