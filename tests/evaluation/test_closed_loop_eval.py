"""``python -m defgoal_sys.evaluate retraction``: resumable rows stamped with model digests.

Runs the real evaluator (real Drake episodes on a coarse mesh, the shipped servo and
grasp checkpoints) on one held-out configuration of a tiny test dataset.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from defgoal_sys.evaluation.closed_loop import CHECKPOINT_DIR, _read_done, main, variant_fingerprints
from tests.train_eval_data import write_goal_dataset

COARSE = ["--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6", "--set", "servo.max_steps=3"]
TEST_SEED = 1_000_000


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("closed_loop_eval")
    test = write_goal_dataset(root / "test", [TEST_SEED], split="test")
    checkpoints = root / "checkpoints"
    checkpoints.mkdir()
    for name in ("retraction_deformernet.pt", "retraction_dense_predictor.pt", "retraction_defgoalnet_10_0.pt"):
        shutil.copy(CHECKPOINT_DIR / name, checkpoints / name)
    return {"root": root, "test": test, "checkpoints": checkpoints}


def _run(setup: dict[str, Path], out: Path, *variants: str) -> int:
    return main(["--test-data", str(setup["test"]), "--checkpoints", str(setup["checkpoints"]), "--out", str(out),
                 "--seeds", "1", "--variants", *variants, *COARSE])


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_rows_carry_digests_and_stale_rows_rerun(setup: dict[str, Path]) -> None:
    out = setup["root"] / "eval"
    assert _run(setup, out, "defgoalnet_10_0", "scripted") == 0
    rows = _rows(out)
    assert [row["variant"] for row in rows] == ["defgoalnet_10_0", "scripted"]
    expected = variant_fingerprints(["defgoalnet_10_0", "scripted"],
                                    {"defgoalnet_10_0": setup["checkpoints"] / "retraction_defgoalnet_10_0.pt"},
                                    setup["checkpoints"] / "retraction_deformernet.pt",
                                    setup["checkpoints"] / "retraction_dense_predictor.pt")
    models = dict(rows[0]["models"])
    assert len(models.pop("scenario")) == 64 and len(models["goal"]) == 64
    assert models == expected["defgoalnet_10_0"]
    assert rows[1]["models"] == {"goal": None, "servo": None, "grasp": None}
    assert rows[0]["steps"] <= 3 and not rows[0]["diverged"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["defgoalnet_10_0"]["episodes"] == 1 and (out / "success_violin.png").stat().st_size > 0

    # Resuming with the same checkpoints runs nothing.
    assert _run(setup, out, "defgoalnet_10_0", "scripted") == 0
    assert len(_rows(out)) == 2

    # A retrained goal model (here: another checkpoint under the same name) makes its rows stale.
    shutil.copy(CHECKPOINT_DIR / "retraction_defgoalnet_100_0.pt", setup["checkpoints"] / "retraction_defgoalnet_10_0.pt")
    assert _run(setup, out, "defgoalnet_10_0", "scripted") == 0
    rows = _rows(out)
    assert [row["variant"] for row in rows] == ["defgoalnet_10_0", "scripted", "defgoalnet_10_0"]
    assert rows[2]["models"]["goal"] != rows[0]["models"]["goal"]
    done = _read_done(out / "episodes.jsonl", {"defgoalnet_10_0": rows[2]["models"]})
    assert done[("defgoalnet_10_0", TEST_SEED)] == rows[2]

    # Another scenario (here one more override) makes the simulated rows stale as well.
    assert main(["--test-data", str(setup["test"]), "--checkpoints", str(setup["checkpoints"]), "--out", str(out),
                 "--seeds", "1", "--variants", "defgoalnet_10_0", "scripted", *COARSE, "--set", "servo.min_steps=2"]) == 0
    rows = _rows(out)
    assert len(rows) == 4 and rows[3]["models"]["scenario"] != rows[2]["models"]["scenario"]


def test_unknown_variant_is_rejected(setup: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _run(setup, setup["root"] / "bad", "defgoalnet_7_7")
    assert exit_info.value.code == 2
    assert "expected names among" in capsys.readouterr().err


def test_rotated_subsets_share_the_configurations_and_pool_by_size() -> None:
    from defgoal_sys.evaluation.closed_loop import pooled_rows, rotation_plan

    variants = ["defgoalnet_10_0", "defgoalnet_10_1", "defgoalnet_10_2", "defgoalnet_100_0", "oracle"]
    seeds = [7, 8, 9, 10]
    plan = rotation_plan(variants, seeds)
    # One 10-demo episode per configuration, subsets in turn; every other variant on every seed.
    assert [v for v, s in plan if v.startswith("defgoalnet_10_")] == [
        "defgoalnet_10_0", "defgoalnet_10_1", "defgoalnet_10_2", "defgoalnet_10_0"]
    assert [s for v, s in plan if v.startswith("defgoalnet_10_")] == seeds
    assert [s for v, s in plan if v == "defgoalnet_100_0"] == seeds
    assert [s for v, s in plan if v == "oracle"] == seeds
    assert len(plan) == 3 * len(seeds)

    rows = [{"variant": v, "seed": s, "success_percentage": float(s)} for v, s in plan]
    pooled, names = pooled_rows(rows, variants)
    assert names == ["defgoalnet_10 (pooled)", "defgoalnet_100_0", "oracle"]
    assert sorted(r["seed"] for r in pooled if r["variant"] == "defgoalnet_10 (pooled)") == seeds
    # A single subset of a size is not a group.
    assert rotation_plan(["defgoalnet_100_0"], seeds) == [("defgoalnet_100_0", s) for s in seeds]
