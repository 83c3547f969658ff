"""The collection CLI with local process workers: results, resume, logs, errors."""

from __future__ import annotations

import fcntl
import os
from dataclasses import replace
from pathlib import Path

import pytest

from defgoal_sys.collect import main
from defgoal_sys.constants import TEST_SEED_OFFSET
from defgoal_sys.data.atomic_io import read_jsonl
from defgoal_sys.data.collector import CollectError, ensure_meta, prepare_out_dir
from defgoal_sys.data.dataset import DEMOS_DIR, FAILED_LOG, LOCK_FILE, DatasetMeta, DemoDataset, write_meta
from defgoal_sys.data.demo_functions import DEMO_FUNCTIONS, MOVED_DEMO_FUNCTIONS, demo_function_path
from defgoal_sys.data.hdf5_format import demo_file_name
from tests.data.collect_helpers import check_directory, run_cli, summary_of
from tests.data.synthetic_demo import DEMO_FUNCTION, TASK, expected_record, outcome_of


def _file_states(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (out / DEMOS_DIR).iterdir()}


def test_collects_exactly_n_and_resumes_without_repeating(tmp_path: Path) -> None:
    out = tmp_path / "train"
    result = run_cli(out, "--workers", "2", demos=12)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = summary_of(result)
    state = check_directory(out)
    assert len(state["demos"]) == 12 == summary["demos"] == summary["new_demos"]
    assert summary["complete"] and summary["stop_reason"] == "target_reached"
    assert summary["attempts"] == 12 + summary["rejected"] + summary["failed"]
    assert state["rejected"] and state["failed"]  # seeds 3, 8 rejected; 7 failed
    failure = read_jsonl(out / FAILED_LOG)[0]
    assert "RuntimeError: synthetic failure for seed" in failure["traceback"]
    assert "synthetic failure" in (out / "collect.log").read_text()

    before = _file_states(out)
    again = summary_of(run_cli(out, "--workers", "2", demos=12))
    assert again["attempts"] == 0 and again["stop_reason"] == "already_complete"
    assert _file_states(out) == before

    more = run_cli(out, "--workers", "2", demos=15)
    assert more.returncode == 0, more.stderr[-3000:]
    grown = check_directory(out)
    assert len(grown["demos"]) == 15 and grown["demos"] > state["demos"]
    assert grown["rejected"] >= state["rejected"] and grown["failed"] >= state["failed"]
    assert all(_file_states(out)[name] == before[name] for name in before)


def test_test_set_keeps_unsuccessful_rollouts_marked(tmp_path: Path) -> None:
    out = tmp_path / "test"
    result = run_cli(out, "--test-set", "--workers", "2", demos=6)
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = DemoDataset(out)
    assert dataset.split == "test"
    assert dataset.seeds == list(range(TEST_SEED_OFFSET, TEST_SEED_OFFSET + 6))
    unsuccessful = [s for s in dataset.seeds if outcome_of(s) == "rejected"]
    assert unsuccessful == [TEST_SEED_OFFSET + 3]
    assert dataset.header(unsuccessful[0]).success is False
    assert dataset.successful_seeds == [s for s in dataset.seeds if s not in unsuccessful]
    for seed in dataset.seeds:
        assert dataset.get(seed).equals(expected_record(seed))
        assert dataset.header(seed).split == "test"
    assert dataset.rejected_seeds == set()


def test_test_set_replaces_a_failed_configuration_with_a_spare_seed(tmp_path: Path) -> None:
    out = tmp_path / "test"
    failing = TEST_SEED_OFFSET + 6
    assert outcome_of(failing) == "failed" and outcome_of(TEST_SEED_OFFSET + 100) == "ok"
    result = run_cli(out, "--test-set", "--workers", "2", demos=8)
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = DemoDataset(out)
    expected = [TEST_SEED_OFFSET + i for i in (0, 1, 2, 3, 4, 5, 7)] + [TEST_SEED_OFFSET + 100]
    assert dataset.seeds == expected
    assert [row["seed"] for row in read_jsonl(out / FAILED_LOG)] == [failing]


def test_worker_death_is_attributed_in_isolation_and_stale_temporaries_removed(
    tmp_path: Path,
) -> None:
    out = tmp_path / "crashy"
    overrides = {"crash_seeds": [2, 5], "sleep_s": 0.2}
    (out / DEMOS_DIR).mkdir(parents=True)
    stale = out / DEMOS_DIR / f".{demo_file_name(1)}.4242.tmp"
    stale.write_bytes(b"half a file")
    args = ("--workers", "2", "--set", "crash_seeds=[2, 5]", "--set", "sleep_s=0.2")
    # Seeds 0-6 hold only 4 good demos (3 is rejected; 2 and 5 crash), so a target of 5
    # cannot be met and every suspect is resolved before the bound stops the run.
    result = run_cli(out, *args, "--max-attempts", "7", demos=5)
    assert result.returncode == 3, result.stderr[-3000:]
    # Innocent seeds in flight with a crashing one are re-run alone, never marked failed
    # (check_directory asserts every failed seed is a predicted failure).
    state = check_directory(out, overrides)
    assert state["demos"] == {0, 1, 4, 6} and state["failed"] == {2, 5}
    entries = {e["seed"]: e for e in read_jsonl(out / FAILED_LOG)}
    assert all("died running this seed alone" in entries[s]["error"] for s in (2, 5))
    assert "re-running it in isolation" in result.stderr
    assert not stale.exists()


def test_worker_deaths_are_attributed_before_a_reached_target_stops_the_run(
    tmp_path: Path,
) -> None:
    # Seed 1 kills the first pool while slow seed 0 is in flight: both are suspects (with
    # any seed queued there), re-run alone in that order. Seed 0's re-run waits (on files,
    # not on time) until 4 demos are written, so the pool, with no seed rejected or
    # failing, must keep its slots while it runs, reach the target with seed 1 still
    # waiting, and then re-run seed 1 alone (and so record its crash) before stopping.
    out = tmp_path / "crashy_reached"
    gate = out / DEMOS_DIR
    overrides = {"crash_seeds": [1], "slow_seeds": [0], "slow_until_demos": 4, "gate_dir": str(gate),
                 "slow_sleep_s": 30.0, "sleep_s": 0.2, "fail_every": 0, "reject_every": 0}
    args = ("--workers", "2", "--set", "crash_seeds=[1]", "--set", "slow_seeds=[0]",
            "--set", "slow_until_demos=4", "--set", f"gate_dir={gate}", "--set", "slow_sleep_s=30.0",
            "--set", "sleep_s=0.2", "--set", "fail_every=0", "--set", "reject_every=0")
    result = run_cli(out, *args, demos=4)
    assert result.returncode == 0, result.stderr[-3000:]
    state = check_directory(out, overrides)
    # Exactly the target: seed 0's demo, after the target, is dropped.
    assert len(state["demos"]) == 4 and 0 not in state["demos"] and summary_of(result)["demos"] == 4
    assert "seed 0: demo dropped (target already reached)" in result.stderr
    entries = {e["seed"]: e for e in read_jsonl(out / FAILED_LOG)}
    assert set(entries) == {1}, (sorted(entries), result.stderr[-3000:])
    assert "died running this seed alone" in entries[1]["error"]


def test_attempt_bound_stops_short_and_says_so(tmp_path: Path) -> None:
    out = tmp_path / "bounded"
    result = run_cli(out, "--max-attempts", "3", demos=10)
    assert result.returncode == 3
    summary = summary_of(result)
    assert summary["stop_reason"] == "max_attempts" and not summary["complete"]
    assert summary["attempts"] == 3 and summary["demos"] == 3
    assert "max attempts (3) reached" in result.stderr


def test_incompatible_rerun_locked_dir_and_unloadable_function_are_refused(
    tmp_path: Path,
) -> None:
    out = tmp_path / "ds"
    assert run_cli(out, demos=2).returncode == 0
    changed = run_cli(out, "--set", "max_points=50", demos=3)
    assert changed.returncode == 2 and "made with other settings" in changed.stderr
    assert "overrides: stored {}, requested {'max_points': 50}" in changed.stderr

    descriptor = os.open(out / LOCK_FILE, os.O_RDWR)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        locked = run_cli(out, demos=3)
    finally:
        os.close(descriptor)
    assert locked.returncode == 2 and "locked by another process" in locked.stderr

    broken = tmp_path / "broken"
    result = run_cli(broken, "--demo-fn", "tests.data.no_such_module:run", demos=2)
    assert result.returncode == 2 and "cannot be loaded" in result.stderr
    assert read_jsonl(broken / FAILED_LOG) == []  # a configuration error burns no seed


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--demos", "0"], "num_demos (--demos): expected >= 1, got 0"),
        (["--demos", "2", "--workers", "0"], "workers (--workers): expected >= 1, got 0"),
        ([], "num_demos: expected an int >= 1 (--demos N), got none"),
        (["--test-set", "--demos", "101"], "expected <= TEST_SET_SIZE = 100"),
        (["--demos", "2", "--seed-start", str(TEST_SEED_OFFSET)], "expected < TEST_SEED_OFFSET"),
        (["--demos", "2", "--set", "novalue"], "--set: expected key=value, got 'novalue'"),
        (["--demos", "2", "--scenario", "/nonexistent.yaml"], "expected an existing file"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arguments: list[str], message: str
) -> None:
    code = main([TASK, "--out", str(tmp_path / "x"), "--demo-fn", DEMO_FUNCTION, *arguments])
    assert code == 2
    assert message in capsys.readouterr().err


def test_unknown_task_and_unwritable_out_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["no_such_task", "--demos", "1", "--out", str(tmp_path / "x")]) == 2
    error = capsys.readouterr().err
    assert "task: expected a registered task ['hand_retraction', 'retraction'" in error
    assert "got 'no_such_task'" in error
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    result = run_cli(blocker / "sub", demos=1)
    assert result.returncode == 2
    assert "expected a creatable, writable directory" in result.stderr


def test_scenario_file_is_pinned_by_its_hash(tmp_path: Path) -> None:
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text("task: synthetic\nsize_m: 0.1\n")
    out = tmp_path / "pinned"
    assert run_cli(out, "--scenario", str(scenario), demos=1).returncode == 0
    meta = DemoDataset(out).meta
    assert meta is not None and meta.scenario_path == str(scenario.resolve())
    assert meta.scenario_sha256 is not None and len(meta.scenario_sha256) == 64
    scenario.write_text("task: synthetic\nsize_m: 0.2\n")  # same path, other content
    changed = run_cli(out, "--scenario", str(scenario), demos=2)
    assert changed.returncode == 2 and "scenario_sha256: stored" in changed.stderr


def test_a_dataset_naming_a_moved_demo_function_resumes(tmp_path: Path) -> None:
    """meta.json of a dataset made before the functions moved to data/demonstrations.py."""
    for old, new in MOVED_DEMO_FUNCTIONS.items():
        assert demo_function_path(old) == new and new in DEMO_FUNCTIONS.values()
    requested = DatasetMeta(task="retraction", split="train", demo_function=DEMO_FUNCTIONS["retraction"])
    out = prepare_out_dir(tmp_path / "old")
    write_meta(out, replace(requested, demo_function="defgoal_sys.tasks.retraction:run_demonstration"))
    ensure_meta(requested, out)  # Same function, old name: no error.
    with pytest.raises(CollectError, match="demo_function: stored"):
        ensure_meta(replace(requested, demo_function=DEMO_FUNCTIONS["hand_retraction"]), out)
