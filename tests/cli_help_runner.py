"""Runs many command lines in forked children of one interpreter that imported the heavy libraries once.

    python tests/cli_help_runner.py < commands.json > results.json

stdin: a JSON object ``{"jobs": [{"argv": [...], "workdir": DIR, "outdir": DIR}, ...],
"parallel": N, "timeout_s": T}``; each ``argv`` is what follows the interpreter on a
command line (``-m MODULE ARGS``, ``-c CODE ARGS`` or ``FILE ARGS``). Each job runs in a
child forked from this process, with ``workdir`` as its working directory and its stdout
and stderr written to ``outdir/stdout`` and ``outdir/stderr``; the child runs the command
as the interpreter would (``runpy`` for ``-m`` and files, with ``sys.argv`` and
``sys.path[0]`` set alike) and exits with the status the interpreter would give. At most
``parallel`` children run at a time; one still running after ``timeout_s`` seconds is
killed (status ``-9``). stdout: a JSON list of ``{"returncode": int, "stdout": str,
"stderr": str}``, one per job, in order.

Importing torch and Drake costs 2-4 s a process; forked children share the parent's
imports, so each command costs only its own modules' import. The project's own modules
are not imported here: each child imports them afresh.
"""

from __future__ import annotations

import importlib
import json
import os
import runpy
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import NoReturn

# Third-party libraries the command lines import; loaded once, before any fork.
PRELOADED = ("numpy", "scipy", "torch", "pydrake.all", "matplotlib.pyplot", "h5py", "zenoh", "yaml",
             "safetensors", "tqdm")


def _exit_status(code: object) -> int:
    """The interpreter's exit status for ``SystemExit(code)``: None 0, an int itself, else 1 (printed)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    sys.stderr.write(f"{code}\n")
    return 1


def _execute(argv: list[str]) -> int:
    """Runs one command line (the arguments after the interpreter) in this process; its exit status."""
    try:
        if argv[0] == "-m":
            sys.argv = ["-m", *argv[2:]]
            sys.path[0] = os.getcwd()
            runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
        elif argv[0] == "-c":
            sys.argv = ["-c", *argv[2:]]
            sys.path[0] = ""
            exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__"})  # noqa: S102
        else:
            sys.argv = list(argv)
            sys.path[0] = str(Path(argv[0]).resolve().parent)
            runpy.run_path(argv[0], run_name="__main__")
    except SystemExit as exit_request:
        return _exit_status(exit_request.code)
    return 0


def _child(job: dict) -> NoReturn:
    """The forked child: redirects its output, runs the job and exits with its status."""
    status = 1
    try:
        outdir = Path(job["outdir"])
        for descriptor, name in ((1, "stdout"), (2, "stderr")):
            handle = os.open(outdir / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(handle, descriptor)
            os.close(handle)
        os.chdir(job["workdir"])
        status = _execute(list(job["argv"]))
    except BaseException:  # noqa: BLE001  (the child must always reach os._exit below)
        traceback.print_exc()
        status = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status & 0xFF)


def _returncode(wait_status: int) -> int:
    """A ``waitpid`` status as ``subprocess`` reports it: the exit status, or minus the signal."""
    if os.WIFSIGNALED(wait_status):
        return -os.WTERMSIG(wait_status)
    return os.WEXITSTATUS(wait_status)


def run_jobs(jobs: list[dict], parallel: int, timeout_s: float) -> list[dict]:
    """Forks a child per job, at most ``parallel`` at a time; their results in job order."""
    for name in PRELOADED:
        try:
            importlib.import_module(name)
        except ImportError:
            pass  # the child that needs it reports the error
    sys.stdout.flush()
    sys.stderr.flush()
    returncodes: dict[int, int] = {}
    running: dict[int, tuple[int, float]] = {}  # pid -> (job index, start time)
    pending = list(range(len(jobs)))
    while pending or running:
        while pending and len(running) < parallel:
            index = pending.pop(0)
            pid = os.fork()
            if pid == 0:
                _child(jobs[index])
            running[pid] = (index, time.monotonic())
        pid, wait_status = os.waitpid(-1, os.WNOHANG)
        if pid:
            index, _ = running.pop(pid)
            returncodes[index] = _returncode(wait_status)
            continue
        for pid, (index, started) in running.items():
            if time.monotonic() - started > timeout_s:
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.02)
    results = []
    for index, job in enumerate(jobs):
        outdir = Path(job["outdir"])
        results.append({"returncode": returncodes[index],
                        "stdout": (outdir / "stdout").read_text(errors="replace"),
                        "stderr": (outdir / "stderr").read_text(errors="replace")})
    return results


if __name__ == "__main__":
    request = json.load(sys.stdin)
    sys.stdout.write(json.dumps(run_jobs(request["jobs"], int(request["parallel"]),
                                         float(request["timeout_s"]))) + "\n")
