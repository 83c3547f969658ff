"""Every command line of the project answers ``--help`` with exit status 0 and a usage text.

The commands are found, not listed by hand: every module of ``defgoal_sys`` and every
script of ``bench/`` and ``scripts/`` with an ``if __name__ == "__main__":`` block, the
subcommands below, and the console scripts of ``pyproject.toml`` ``[project.scripts]``
(run as their installed wrapper does: ``sys.exit(function())`` with ``sys.argv`` set).
Each runs in a process of its own (``tests/cli_help_runner.py`` forks it from one
interpreter that imported torch and Drake once, 2-4 s, instead of once per command), in an
empty working directory, with this checkout first on ``PYTHONPATH``; it must write
nothing there (``--help`` is not an output path).
"""

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAIN_BLOCK = re.compile(r'^if __name__ == "__main__":', re.MULTILINE)
# Subcommands with options of their own: (module, subcommand).
SUBCOMMANDS = [
    ("defgoal_sys.collect", "import"),
    ("defgoal_sys.evaluate", "goal"),
    ("defgoal_sys.evaluate", "retraction"),
    ("defgoal_sys.evaluate", "wrapping"),
    ("defgoal_sys.train", "goal"),
    ("defgoal_sys.train", "servo"),
    ("defgoal_sys.train", "grasp"),
]
# Commands the discovery must find (it finds more): guards against a discovery that finds nothing.
EXPECTED = {"python -m defgoal_sys.sim", "python -m defgoal_sys.services", "python -m defgoal_sys.train",
            "python -m defgoal_sys.scene.psm", "python bench/sim_speed.py", "python scripts/mutation_check.py",
            "defgoal-sim", "defgoal-services"}
TIMEOUT_S = 120  # seconds, per command


def _has_main_block(path: Path) -> bool:
    """Whether the file runs something when executed as a program."""
    return MAIN_BLOCK.search(path.read_text(encoding="utf-8")) is not None


def _module_name(path: Path) -> str:
    """The dotted module name of a file under the repository (a package for ``__main__.py``)."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__main__":
        parts.pop()
    return ".".join(parts)


def discover_commands() -> dict[str, list[str]]:
    """Every command line, as ``label -> argv`` (after the interpreter), ``--help`` appended."""
    commands: dict[str, list[str]] = {}
    for path in sorted((REPO / "defgoal_sys").rglob("*.py")):
        if _has_main_block(path):
            module = _module_name(path)
            commands[f"python -m {module}"] = ["-m", module, "--help"]
    for module, subcommand in SUBCOMMANDS:
        commands[f"python -m {module} {subcommand}"] = ["-m", module, subcommand, "--help"]
    for folder in ("bench", "scripts"):
        for path in sorted((REPO / folder).glob("*.py")):
            if _has_main_block(path):
                commands[f"python {folder}/{path.name}"] = [str(path), "--help"]
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    for name, target in sorted(scripts.items()):
        module, function = target.split(":")
        wrapper = f"import sys; sys.argv[0] = {name!r}; from {module} import {function}; sys.exit({function}())"
        commands[name] = ["-c", wrapper, "--help"]
    return commands


COMMANDS = discover_commands()


def test_discovery_finds_the_known_commands():
    assert EXPECTED <= set(COMMANDS), sorted(EXPECTED - set(COMMANDS))


@pytest.fixture(scope="module")
def help_runs(tmp_path_factory) -> dict[str, tuple[dict, list[str]]]:
    """Runs every command's ``--help``; label -> (``returncode``/``stdout``/``stderr``, files it left)."""
    environment = {**os.environ,
                   "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    jobs = []
    for index, arguments in enumerate(COMMANDS.values()):
        jobs.append({"argv": arguments, "workdir": str(tmp_path_factory.mktemp(f"cli_{index}_cwd")),
                     "outdir": str(tmp_path_factory.mktemp(f"cli_{index}_out"))})
    request = {"jobs": jobs, "parallel": max(2, os.cpu_count() or 1), "timeout_s": TIMEOUT_S}
    runner = subprocess.run([sys.executable, str(REPO / "tests" / "cli_help_runner.py")], input=json.dumps(request),
                            cwd=REPO, env=environment, capture_output=True, text=True, timeout=4 * TIMEOUT_S)
    assert runner.returncode == 0, runner.stderr[-2000:]
    results = json.loads(runner.stdout)
    return {label: (result, sorted(entry.name for entry in Path(job["workdir"]).iterdir()))
            for label, result, job in zip(COMMANDS, results, jobs)}


@pytest.mark.parametrize("label", list(COMMANDS))
def test_help_exits_zero_with_usage(label, help_runs):
    result, left = help_runs[label]
    assert result["returncode"] == 0, f"{label} --help: exit {result['returncode']}\n{result['stderr'][-2000:]}"
    assert result["stdout"].lower().startswith("usage:"), f"{label} --help printed:\n{result['stdout'][:500]}"
    assert left == [], f"{label} --help wrote {left}"
