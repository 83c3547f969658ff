"""Helpers for the collector tests: run the real CLI, check a dataset directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from defgoal_sys.data.atomic_io import read_jsonl
from defgoal_sys.data.dataset import DEMOS_DIR, FAILED_LOG, REJECTED_LOG, DemoDataset
from defgoal_sys.data.hdf5_format import read_demo_file, seed_from_file_name
from tests.data.synthetic_demo import DEMO_FUNCTION, TASK, expected_record, outcome_of

REPO_ROOT = Path(__file__).resolve().parents[2]


def cli_env() -> dict[str, str]:
    """Environment for CLI subprocesses: the repository importable, one thread each."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    env["OMP_NUM_THREADS"] = "1"
    return env


def cli_command(out: Path, *args: str, demos: int | None = None) -> list[str]:
    """``python -m defgoal_sys.collect synthetic --out OUT --demo-fn ... ARGS``."""
    command = [sys.executable, "-m", "defgoal_sys.collect", TASK, "--out", str(out),
               "--demo-fn", DEMO_FUNCTION, "--no-progress"]
    if demos is not None:
        command += ["--demos", str(demos)]
    return command + list(args)


def run_cli(out: Path, *args: str, demos: int | None = None,
            timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Runs the collector CLI to completion."""
    return subprocess.run(cli_command(out, *args, demos=demos), cwd=REPO_ROOT, env=cli_env(),
                          capture_output=True, text=True, timeout=timeout_s, check=False)


def summary_of(result: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    """The JSON summary on the last stdout line (fails with stderr shown)."""
    lines = result.stdout.strip().splitlines()
    assert lines, f"no summary; rc={result.returncode}; stderr:\n{result.stderr[-3000:]}"
    return json.loads(lines[-1])


def check_directory(out: Path, overrides: dict[str, Any] | None = None) -> dict[str, set[int]]:
    """Asserts every invariant of a (possibly interrupted) collection directory.

    Every ``demo_<seed>.hdf5`` reads back exactly as the synthetic demonstrator made it;
    the reader lists exactly those files (no temporary file is readable as a demo); the
    logs hold only seeds whose predicted outcome matches; no seed has two outcomes.

    Returns:
        ``{"demos", "rejected", "failed"}`` seed sets.
    """
    if not out.exists():  # killed before it created the directory
        return {"demos": set(), "rejected": set(), "failed": set()}
    demo_files = {seed_from_file_name(p.name): p for p in (out / DEMOS_DIR).glob("demo_*")}
    assert None not in demo_files, sorted(p.name for p in (out / DEMOS_DIR).iterdir())
    for seed, path in demo_files.items():
        record, header = read_demo_file(path)
        assert record.equals(expected_record(seed, overrides)), path
        assert header.split == "train" and header.success
    dataset = DemoDataset(out)
    assert set(dataset.seeds) == set(demo_files)
    assert all(path.name.endswith(".tmp") for path, _ in dataset.skipped), dataset.skipped
    rejected_entries = read_jsonl(out / REJECTED_LOG)
    failed_entries = read_jsonl(out / FAILED_LOG)
    rejected = {entry["seed"] for entry in rejected_entries}
    failed = {entry["seed"] for entry in failed_entries}
    assert len(rejected) == len(rejected_entries) and len(failed) == len(failed_entries)
    assert all(outcome_of(seed, overrides) == "rejected" for seed in rejected)
    assert all(outcome_of(seed, overrides) in ("failed", "crash") for seed in failed)
    assert all(outcome_of(seed, overrides) == "ok" for seed in demo_files)
    demos = set(demo_files)
    assert not (demos & rejected) and not (demos & failed) and not (rejected & failed)
    return {"demos": demos, "rejected": rejected, "failed": failed}
