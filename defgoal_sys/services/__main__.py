"""Command line: serve goal / action / grasp-point services over Zenoh.

Examples::

    python -m defgoal_sys.services goal --task retraction
    python -m defgoal_sys.services goal action --task retraction --untrained  # + grasp_point
    python -m defgoal_sys.services action --task wrapping --listen tcp/127.0.0.1:7448

Prints one JSON line ``{"event": "ready", ...}`` (bound endpoints, exposure warnings, key
expressions served) once every queryable and liveliness token is declared, and one ``{"event": "stopped", ...}``
line with per-service counters after a clean shutdown on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence

import zenoh

from defgoal_sys.nets.pipelines import DEFAULT_CHECKPOINT_DIR, ModelLoadError, load_pipelines
from defgoal_sys.services.config import (
    bound_endpoints,
    build_config,
    check_tls,
    describe_config,
    exposure_warnings,
    parse_override,
)
from defgoal_sys.services.keys import SERVICES
from defgoal_sys.services.server import (
    DuplicateServiceError,
    ServiceServer,
    select_services,
    serve_until,
)
from defgoal_sys.tasks.registry import TASK_NAMES

_LOG = logging.getLogger("defgoal_sys.services")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m defgoal_sys.services``."""
    parser = argparse.ArgumentParser(
        prog="python -m defgoal_sys.services",
        description="Serve DefGoalNet / DeformerNet / grasp-point services over Zenoh.",
    )
    parser.add_argument(
        "services",
        nargs="+",
        choices=SERVICES,
        help="services to serve; 'action' also serves 'grasp_point' (see --without-grasp-point)",
    )
    parser.add_argument(
        "--without-grasp-point",
        action="store_true",
        help="with 'action': serve the action service alone",
    )
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--checkpoint-dir", default=str(DEFAULT_CHECKPOINT_DIR))
    parser.add_argument(
        "--untrained",
        action="store_true",
        help="serve randomly initialised networks (fixed --seed)",
    )
    parser.add_argument(
        "--allow-untrained",
        action="store_true",
        help="use a checkpoint where present, a randomly initialised network where missing",
    )
    parser.add_argument(
        "--allow-unverified",
        action="store_true",
        help="load checkpoints without a weights digest (schema version 1), with a warning; "
        "refused by default because their weights cannot be verified",
    )
    parser.add_argument(
        "--allow-duplicate",
        action="store_true",
        help="start even if another instance already serves the same task and service "
        "(both would answer every request); warns instead of exiting with status 4",
    )
    parser.add_argument("--seed", type=int, default=0, help="initialisation seed for --untrained")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument(
        "--config", default=None, help="json5 Zenoh config (default services/zenoh_service.json5)"
    )
    parser.add_argument(
        "--listen", action="append", default=None, help="listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", default=None, help="connect endpoint (repeatable)"
    )
    parser.add_argument(
        "--cfg", action="append", default=[], help="Zenoh override KEY:JSON5VALUE (repeatable)"
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    return parser


def _install_signal_handlers(stop: threading.Event) -> None:
    def handle(signum: int, _frame: object) -> None:
        _LOG.info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, handle)


def _print_event(line: dict[str, object]) -> bool:
    """Prints one JSON event line to stdout; ``False`` if stdout is gone.

    A reader that closed its end of the pipe (or a closed stdout) must not crash the service
    or print a traceback: the line is dropped with a warning, and stdout is pointed at
    ``/dev/null`` so that later prints and the interpreter's final flush stay silent.
    """
    try:
        print(json.dumps(line), flush=True)
        return True
    except (BrokenPipeError, ValueError, OSError) as error:  # ValueError: stdout closed
        _LOG.warning("could not print the %s line (stdout closed: %s)", line.get("event"), error)
        _silence_stdout()
        return False


def _silence_stdout() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no usable stdout descriptor at all: replace the object
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - lives until the process exits


def _announce(server: ServiceServer, config_summary: dict[str, object], bound: list[str]) -> None:
    line = {
        "event": "ready",
        "task": server.task,
        "listen": bound,
        "listen_configured": config_summary["listen"],
        "connect": config_summary["connect"],
        "exposure": exposure_warnings(config_summary, bound),
        "instance": server.instance,
        "keys": server.keys,
        "liveliness": server.liveliness_keys,
    }
    for service, key in server.keys.items():
        _LOG.info("%s: key %s, listening on %s", service, key, ", ".join(bound) or "-")
    _print_event(line)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the services until SIGINT/SIGTERM.

    The Zenoh session is opened before the (slow) model loading, so a taken port fails
    fast; liveliness tokens appear only once the models are loaded and the queryables up.

    Returns:
        Process exit status: 0 after a clean shutdown, 2 on bad arguments, configuration or
        checkpoints, 3 if the Zenoh session cannot be opened (e.g. port in use), 4 if
        another instance already serves one of the services (see ``--allow-duplicate``).
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    # A closed stderr must not turn every log call into a printed "Logging error" traceback.
    logging.raiseExceptions = False
    try:
        services = select_services(
            args.services, action_with_grasp_point=not args.without_grasp_point
        )
        config = build_config(
            "service",
            config_file=args.config,
            listen=args.listen,
            connect=args.connect,
            overrides=dict(parse_override(text) for text in args.cfg),
        )
        check_tls(config)
    except ValueError as error:  # ZenohConfigError is a ValueError
        _LOG.error("%s", error)
        return 2
    summary = describe_config(config)
    stop = threading.Event()
    _install_signal_handlers(stop)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as error:
        _LOG.error("cannot open Zenoh session (listen %s): %s", summary["listen"], error)
        return 3
    with session:
        bound = bound_endpoints(summary["listen"])
        for warning in exposure_warnings(summary, bound):
            _LOG.warning("EXPOSED: %s", warning)
        import torch  # deferred: slow to import, and not needed to fail on bad arguments

        torch.set_num_threads(max(1, args.threads))
        try:
            models = load_pipelines(
                args.task,
                args.checkpoint_dir,
                services=services,
                allow_untrained=args.allow_untrained,
                untrained=args.untrained,
                seed=args.seed,
                allow_unverified=args.allow_unverified,
            )
        except ModelLoadError as error:
            _LOG.error("%s", error)
            return 2
        try:
            stats = serve_until(
                session,
                args.task,
                models,
                stop,
                on_ready=lambda server: _announce(server, summary, bound),
                allow_duplicate=args.allow_duplicate,
            )
        except DuplicateServiceError as error:
            _LOG.error("%s", error)
            return 4
    result = {
        service: {"ok": value.ok, "errors": dict(value.errors)} for service, value in stats.items()
    }
    _print_event({"event": "stopped", "task": args.task, "stats": result})
    return 0


if __name__ == "__main__":
    sys.exit(main())
