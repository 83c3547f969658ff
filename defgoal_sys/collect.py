"""Collect demonstrations into a crash-safe, resumable dataset directory, or import real ones.

Usage::

    python -m defgoal_sys.collect retraction --demos 100 --out data/retraction_train --workers 2
    python -m defgoal_sys.collect retraction --test-set --out data/retraction_test
    python -m defgoal_sys.collect retraction --demos 10 --out DIR --set tissue.resolution=2 \
        --ray-address local
    python -m defgoal_sys.collect import --from recordings/ --out data/hand_train --units mm

Re-running with the same ``--out`` resumes: seeds already stored, rejected or failed are
not tried again. Progress goes to stderr (tqdm) and the log to stderr and ``DIR/collect.log``;
the last line on stdout is a JSON summary. Exit codes: 0 target reached, 2 bad arguments
(or unusable/locked ``--out``, or a demo function that cannot be loaded), 3 stopped short
of the target (attempt bound or seeds exhausted; the summary says which), 130 interrupted.

``import`` (must be the first argument) turns recorded point clouds into the same dataset
format (:mod:`defgoal_sys.data.importer`; ``docs/dataset.md``, "Importing real
recordings"). Exit codes: 0 every demo found is in ``--out``, 2 bad arguments (no
``--from``, a missing ``--from`` directory or one holding no demo directory / ``.npz`` at
all, ``--units`` needed but missing, unusable/locked/incompatible ``--out``), 3 some demos
could not be imported (each named in the log, ``OUT/rejected.jsonl`` and the summary's
``skipped``; this includes the case where none could be), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

import yaml
from tqdm.contrib.logging import logging_redirect_tqdm

from defgoal_sys.data.collector import CollectConfig, CollectError, collect
from defgoal_sys.data.hdf5_format import SPLIT_TRAIN, SPLITS
from defgoal_sys.data.importer import DEFAULT_TASK, UNITS, ImportConfig, import_recordings

EXIT_OK = 0
EXIT_BAD_ARGUMENTS = 2
EXIT_INCOMPLETE = 3
EXIT_INTERRUPTED = 130
IMPORT_COMMAND = "import"


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """Parses ``--set key=value`` items; values are read as YAML scalars/lists.

    Args:
        items: Strings like ``"tissue.resolution=2"`` or ``"material.E=3e4"``.

    Returns:
        Dotted key -> parsed value (``"2"`` -> 2, ``"true"`` -> True, ``"[1, 2]"`` ->
        [1, 2], anything else stays a string), in the given order; a later item wins.

    Raises:
        CollectError: If an item has no ``=``, an empty key or an unparsable value.
    """
    overrides: dict[str, Any] = {}
    for item in items:
        key, separator, text = item.partition("=")
        key = key.strip()
        if not separator or not key:
            raise CollectError(f"--set: expected key=value, got {item!r}")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as error:
            raise CollectError(f"--set {key}: expected a YAML value, got {text!r}") from error
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as error:
            raise CollectError(
                f"--set {key}: expected a JSON-compatible value, got {text!r} ({error})"
            ) from error
        overrides[key] = value
    return overrides


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m defgoal_sys.collect``."""
    parser = argparse.ArgumentParser(
        prog="python -m defgoal_sys.collect",
        description="Collect scripted demonstrations into a crash-safe dataset directory.",
        epilog=f"To import real recorded demonstrations instead: python -m defgoal_sys.collect "
               f"{IMPORT_COMMAND} --from DIR --out OUT (see '{IMPORT_COMMAND} --help').",
    )
    parser.add_argument("task", help=f"task name, e.g. retraction (or '{IMPORT_COMMAND}' as "
                                     f"the first argument: import real recordings)")
    parser.add_argument("--demos", type=int, default=None,
                        help="demos DIR must hold (training: successful ones; with "
                             "--test-set default and at most 100)")
    parser.add_argument("--out", required=True, help="dataset directory (resumed if present)")
    parser.add_argument("--workers", type=int, default=1, help="parallel workers (default 1)")
    parser.add_argument("--seed-start", type=int, default=0,
                        help="first training seed (default 0)")
    parser.add_argument("--test-set", action="store_true",
                        help="collect the held-out test configurations (seeds from 1000000), "
                             "keeping rollouts regardless of success")
    parser.add_argument("--scenario", default=None, help="scenario YAML for the demonstrator")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="scenario override (repeatable)")
    parser.add_argument("--ray-address", default=None,
                        help="run on Ray: 'local' starts a private instance, else a cluster "
                             "address")
    parser.add_argument("--demo-fn", default=None, metavar="MODULE:FUNCTION",
                        help="demonstration function (default: the task's registered one)")
    parser.add_argument("--max-attempts", type=int, default=None,
                        help="bound on seeds tried in this run (default 10 x missing + 10)")
    parser.add_argument("--max-tasks-per-child", type=int, default=20,
                        help="average jobs per local worker process before the pool is "
                             "recycled, to bound leaks (default 20)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="try seeds recorded in failed.jsonl again")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--log-level", default="INFO",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="stderr log level")
    return parser


def build_import_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m defgoal_sys.collect import``."""
    parser = argparse.ArgumentParser(
        prog=f"python -m defgoal_sys.collect {IMPORT_COMMAND}",
        description="Import real recorded demonstrations (point-cloud files) into a dataset "
                    "directory that train/evaluate read like a collected one.",
        epilog="DIR holds one demo per sub-directory (initial.*, final.*, context.* with * "
               "in ply, pcd, npz, npy; optional meta.json {\"units\": \"mm\", \"seed\": 7} "
               "and waypoints/*) or per NAME.npz (arrays initial, final, context, optional "
               "units, seed), in sorted name order. Re-running imports only new demos. Exit "
               "status: 0 all imported, 2 bad arguments, 3 some demos skipped (named in the "
               "summary and OUT/rejected.jsonl). Format: docs/dataset.md.",
    )
    parser.add_argument("--from", dest="source", required=True, metavar="DIR",
                        help="directory of recorded demonstrations")
    parser.add_argument("--out", required=True, help="dataset directory (resumed if present)")
    parser.add_argument("--task", default=DEFAULT_TASK,
                        help=f"task name stored in the dataset (default {DEFAULT_TASK})")
    parser.add_argument("--units", choices=UNITS, default=None,
                        help="unit of the input clouds where a demo does not declare its own "
                             "(required unless every demo does); mm are converted to m")
    parser.add_argument("--split", choices=SPLITS, default=SPLIT_TRAIN,
                        help="dataset split (default train)")
    parser.add_argument("--first-seed", type=int, default=None,
                        help="seed of the first demo without a declared seed, then the next "
                             "free ones (default 0 for train, 1000000 for test)")
    parser.add_argument("--log-level", default="INFO",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="stderr log level")
    return parser


def import_main(argv: Sequence[str]) -> int:
    """Runs ``python -m defgoal_sys.collect import ARGS``; returns the exit code.

    Args:
        argv: The arguments after ``import``.
    """
    parser = build_import_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    _set_console_level(args.log_level)
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        config = ImportConfig(
            source_dir=args.source, out_dir=args.out, task=args.task, units=args.units,
            split=args.split, first_seed=args.first_seed,
        )
        summary = import_recordings(config)
    except CollectError as error:
        parser.print_usage(sys.stderr)
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    except KeyboardInterrupt:
        print(f"{parser.prog}: aborted; the demos already written are kept", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(json.dumps(summary.to_json(), sort_keys=True), flush=True)
    if summary.interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if summary.complete else EXIT_INCOMPLETE


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """Builds the validated run configuration from parsed arguments.

    Raises:
        CollectError: On invalid values (expected vs got).
    """
    return CollectConfig(
        task=args.task,
        out_dir=args.out,
        num_demos=args.demos,
        workers=args.workers,
        seed_start=args.seed_start,
        test_set=args.test_set,
        scenario_path=args.scenario,
        overrides=parse_overrides(args.overrides),
        ray_address=args.ray_address,
        demo_function=args.demo_fn,
        max_attempts=args.max_attempts,
        max_tasks_per_child=args.max_tasks_per_child,
        retry_failed=args.retry_failed,
        progress=not args.no_progress,
    )


def _set_console_level(level_name: str) -> None:
    """Applies the stderr log level to the console handlers (collect.log keeps INFO)."""
    for handler in logging.getLogger().handlers:
        handler.setLevel(getattr(logging, level_name))


def _raise_keyboard_interrupt(signum: int, frame: object) -> None:
    """SIGTERM handler: stop like Ctrl-C (durable outcomes stay, in-flight ones drop)."""
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the CLI; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == IMPORT_COMMAND:
        return import_main(argv[1:])
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if args.task == IMPORT_COMMAND:
        parser.error(f"{IMPORT_COMMAND}: expected as the first argument "
                     f"(python -m defgoal_sys.collect {IMPORT_COMMAND} --from DIR --out OUT)")
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        config = config_from_args(args)
    except CollectError as error:
        parser.print_usage(sys.stderr)
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        with logging_redirect_tqdm():
            _set_console_level(args.log_level)
            summary = collect(config)
    except CollectError as error:
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    except KeyboardInterrupt:
        # Second interrupt while waiting for running demos: workers were terminated.
        # Exit at once; joining their pools' threads at interpreter exit could block.
        print(f"{parser.prog}: aborted; the demos already written are kept", file=sys.stderr)
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)
    print(json.dumps(summary.to_json(), sort_keys=True), flush=True)
    if summary.stop_reason == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_OK if summary.complete else EXIT_INCOMPLETE


if __name__ == "__main__":
    sys.exit(main())
