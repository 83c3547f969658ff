"""``python -m defgoal_sys.collect import``: recorded clouds -> dataset, errors, resume.

The recordings are written here (PLY ascii/binary, PCD ascii/binary, NPY, NPZ, in m and
mm) with the independent writers of ``tests/data/test_cloud_files.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from defgoal_sys.collect import main
from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, BATCH_SEEDS
from defgoal_sys.data import importer
from defgoal_sys.data.atomic_io import read_jsonl
from defgoal_sys.data.dataset import DEMOS_DIR, REJECTED_LOG, DemoDataset, read_meta
from defgoal_sys.data.hdf5_format import demo_file_name, seed_from_file_name
from tests.data.collect_helpers import REPO_ROOT, cli_env, run_cli
from tests.data.test_cloud_files import sample_points, write_pcd, write_ply

MM = 1000.0


def _demo_dir(root: Path, name: str, files: dict[str, Any], meta: dict | None = None) -> Path:
    """A demo directory: ``files`` maps a file name to an ``(N, 3)`` array (written by its
    suffix: ``.ply``/``.pcd`` ascii, ``.bply``/``.bpcd`` binary, ``.npy``, ``.npz``), to
    raw bytes, or to None (no such file)."""
    directory = root / name
    directory.mkdir(parents=True, exist_ok=True)
    for file_name, content in files.items():
        if content is None:
            continue
        target = directory / file_name
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            target.write_bytes(content)
        elif file_name.endswith(".bply"):
            write_ply(target.with_suffix(".ply"), content, binary=True)
        elif file_name.endswith(".bpcd"):
            write_pcd(target.with_suffix(".pcd"), content, binary=True)
        elif file_name.endswith(".ply"):
            write_ply(target, content)
        elif file_name.endswith(".pcd"):
            write_pcd(target, content)
        elif file_name.endswith(".npy"):
            np.save(target, content)
        elif file_name.endswith(".npz"):
            np.savez(target, content)
    if meta is not None:
        (directory / "meta.json").write_text(json.dumps(meta))
    return directory


def _clouds(seed: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Initial / final / context clouds (metres unless ``scale`` says otherwise)."""
    return {
        "initial": sample_points(40, seed) * np.float32(scale),
        "final": (sample_points(35, seed + 100) + np.float32(0.02)) * np.float32(scale),
        "context": sample_points(30, seed + 200, scale=0.03) * np.float32(scale),
    }


def _npz_demo(root: Path, name: str, clouds: dict[str, np.ndarray], **scalars: Any) -> Path:
    path = root / name
    np.savez(path, **clouds, **{key: np.array(value) for key, value in scalars.items()})
    return path


def _import(
    capsys: pytest.CaptureFixture[str], source: Path, out: Path, *args: str
) -> tuple[int, dict]:
    """Runs the CLI in-process; returns the exit code and the JSON summary (or {})."""
    code = main(["import", "--from", str(source), "--out", str(out), *args])
    lines = capsys.readouterr().out.strip().splitlines()
    return code, (json.loads(lines[-1]) if lines else {})


def _seeds_on_disk(out: Path) -> list[int]:
    return sorted(seed_from_file_name(p.name) for p in (out / DEMOS_DIR).glob("demo_*.hdf5"))


def test_round_trip_all_formats_units_and_waypoints(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    a, b, c, d = _clouds(1), _clouds(2, scale=MM), _clouds(3, scale=MM), _clouds(4)
    waypoints_mm = [sample_points(20, 50) * np.float32(MM), sample_points(25, 51) * np.float32(MM)]
    _demo_dir(source, "a_ply_pcd",
              {"initial.ply": a["initial"], "final.bply": a["final"], "context.pcd": a["context"]},
              meta={"note": "first", "units": "m"})
    _demo_dir(source, "b_mm", {"initial.bpcd": b["initial"], "final.npy": b["final"],
                               "context.npz": b["context"], "waypoints/000.ply": waypoints_mm[0],
                               "waypoints/001.bply": waypoints_mm[1]}, meta={"units": "mm"})
    _npz_demo(source, "c_single.npz", c, units="mm")
    _demo_dir(source, "d_seeded", {"initial.npy": d["initial"], "final.npy": d["final"],
                                   "context.npy": d["context"]}, meta={"seed": 40})
    (source / "README.txt").write_text("notes of the recording session\n")

    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 0, summary
    assert summary["imported"] == [
        {"source": "a_ply_pcd", "seed": 0}, {"source": "b_mm", "seed": 1},
        {"source": "c_single.npz", "seed": 2}, {"source": "d_seeded", "seed": 40},
    ]
    assert summary["skipped"] == [] and summary["ignored"] == ["README.txt"]
    assert summary["found"] == 4 == summary["new_demos"] == summary["demos"] and summary["complete"]

    dataset = DemoDataset(out)
    assert dataset.seeds == [0, 1, 2, 40] and dataset.skipped == []
    meta = read_meta(out)
    assert (meta.task, meta.split, meta.demo_function) == ("hand_retraction", "train", "import")
    expected = {0: (a, "m", 1.0), 1: (b, "mm", 1e-3), 2: (c, "mm", 1e-3), 40: (d, "m", 1.0)}
    for seed, (clouds, unit, factor) in expected.items():
        record = dataset.get(seed)
        assert record.task == "hand_retraction" and record.success
        assert record.success_percentage == 100.0
        assert set(record.units.values()) <= {"m", "percent"}
        assert record.scene_params["source"] == "import"
        assert record.scene_params["source_units"] == unit
        for role, field in (("initial", "initial_object_cloud"), ("final", "final_object_cloud"),
                            ("context", "context_cloud")):
            stored = getattr(record, field)
            assert stored.dtype == np.float32 and stored.shape == clouds[role].shape
            if unit == "m":
                np.testing.assert_array_equal(stored, clouds[role])
            else:  # mm -> m within float32 precision
                np.testing.assert_allclose(
                    stored, clouds[role].astype(np.float64) * factor, rtol=1e-6
                )
    first = dataset.get(0).scene_params
    assert first["source_path"] == str((source / "a_ply_pcd").resolve())
    assert first["source_files"] == ["initial.ply", "final.ply", "context.pcd", "meta.json"]
    assert first["source_meta"] == {"note": "first", "units": "m"}
    assert first["source_units_from"] == "demo"
    assert dataset.get(40).scene_params["source_units_from"] == "--units"
    mm_demo = dataset.get(1)
    assert mm_demo.num_waypoints == 2
    for stored, original in zip(mm_demo.waypoint_clouds, waypoints_mm):
        np.testing.assert_allclose(stored, original.astype(np.float64) / MM, rtol=1e-6)
    assert dataset.get(0).num_waypoints == 0
    arrays = dataset.goal_training_arrays(num_points=64)
    assert arrays[BATCH_CURRENT].shape == (4, 64, 3) == arrays[BATCH_GOAL].shape
    assert arrays[BATCH_CONTEXT].shape == (4, 64, 3)
    assert arrays[BATCH_SEEDS].tolist() == [0, 1, 2, 40]


def test_imported_sets_train_and_open_as_test_set(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import torch

    from defgoal_sys.evaluation.goal import open_test_set
    from defgoal_sys.train import main as train_main

    torch.set_num_threads(1)
    source = tmp_path / "recordings"
    source.mkdir()
    for index in range(6):
        _npz_demo(source, f"demo_{index:02d}.npz", _clouds(10 + index))
    code, summary = _import(capsys, source, tmp_path / "train_set", "--units", "m")
    assert code == 0 and [item["seed"] for item in summary["imported"]] == list(range(6))
    checkpoint = tmp_path / "goal.pt"
    assert train_main(["goal", "--data", str(tmp_path / "train_set"), "--demos", "4", "--out",
                       str(checkpoint), "--steps", "2", "--num-points", "32", "--batch-size", "4",
                       "--no-progress"]) == 0
    assert checkpoint.is_file()
    capsys.readouterr()

    code, summary = _import(capsys, source, tmp_path / "test_set", "--units", "m",
                            "--split", "test")
    assert code == 0
    assert [item["seed"] for item in summary["imported"]] == list(range(1_000_000, 1_000_006))
    held_out = open_test_set(tmp_path / "test_set", successful_only=False)
    assert held_out.seeds == list(range(1_000_000, 1_000_006))
    assert held_out.arrays(32)[BATCH_GOAL].shape == (6, 32, 3)


def _bad_recordings(source: Path) -> dict[str, tuple[str, str]]:
    """Good demos good_a, good_b, good_c.npz and one broken demo per kind of problem.

    Returns:
        Broken demo name -> (offending file name, a piece of the expected message).
    """
    good = _clouds(5)
    text = {f"{role}.npy": cloud for role, cloud in good.items()}
    _demo_dir(source, "good_a", {"initial.ply": good["initial"], "final.ply": good["final"],
                                 "context.ply": good["context"]})
    _demo_dir(source, "good_b", dict(text))
    _npz_demo(source, "good_c.npz", _clouds(6))
    _demo_dir(source, "bad_empty_ply", {**text, "initial.npy": None, "initial.ply": b""})
    truncated = _demo_dir(source, "bad_truncated_ply",
                          {**text, "final.npy": None, "final.bply": good["final"]})
    (truncated / "final.ply").write_bytes((truncated / "final.ply").read_bytes()[:-100])
    no_fields = _demo_dir(source, "bad_pcd_fields",
                          {**text, "context.npy": None, "context.pcd": good["context"]})
    header = (no_fields / "context.pcd").read_text().replace("FIELDS intensity x y z normal\n", "")
    (no_fields / "context.pcd").write_text(header)
    nan_cloud = good["initial"].copy()
    nan_cloud[3, 1] = np.nan
    _demo_dir(source, "bad_nan", {**text, "initial.npy": nan_cloud})
    _demo_dir(source, "bad_shape", {**text, "final.npy": good["final"][:, :2]})
    _demo_dir(source, "bad_text_ply", {**text, "initial.npy": None,
                                       "initial.ply": b"this is a text file, not a cloud\n"})
    _demo_dir(source, "bad_missing_final", {**text, "final.npy": None})
    _demo_dir(source, "bad_scale", {key: value * np.float32(MM) for key, value in text.items()},
              meta={"units": "m"})
    _npz_demo(source, "bad_npz.npz", {"initial": good["initial"], "final": good["final"]})
    return {
        "bad_empty_ply": ("initial.ply", "got an empty file (0 bytes)"),
        "bad_truncated_ply": ("final.ply", "PLY binary: truncated data"),
        "bad_pcd_fields": ("context.pcd", "expected a FIELDS line"),
        "bad_nan": ("initial.npy", "expected finite coordinates, got 1 of 40 points with NaN/inf"),
        "bad_shape": ("final.npy", "expected shape (N, 3), got (35, 2)"),
        "bad_text_ply": ("initial.ply", "not a PLY file"),
        "bad_missing_final": ("final.{ply,pcd,npz,npy}",
                              "missing: expected one final.{ply,pcd,npz,npy} file"),
        "bad_scale": ("initial.npy", "looks like mm"),
        "bad_npz.npz": ("bad_npz.npz", "(missing ['context'])"),
    }


def _run_import_cli(source: Path, out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "defgoal_sys.collect", "import", "--from", str(source),
               "--out", str(out), *args]
    return subprocess.run(command, cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True,
                          timeout=120, check=False)


def test_broken_files_are_named_and_good_demos_imported(tmp_path: Path) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    source.mkdir()
    broken = _bad_recordings(source)
    result = _run_import_cli(source, out, "--units", "m")
    assert result.returncode == 3, result.stderr[-3000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["imported"] == [{"source": "good_a", "seed": 0}, {"source": "good_b", "seed": 1},
                                   {"source": "good_c.npz", "seed": 2}]
    assert not summary["complete"] and summary["found"] == 12
    skipped = {entry["source"]: entry for entry in summary["skipped"]}
    assert set(skipped) == set(broken)
    for name, (file_name, message) in broken.items():
        entry = skipped[name]
        assert Path(entry["file"]).name == file_name, entry
        assert message in entry["error"], entry
        assert f"skipping {name}: " in result.stderr and file_name in result.stderr
    logged = read_jsonl(out / REJECTED_LOG)
    assert sorted(Path(entry["source"]).name for entry in logged) == sorted(broken)
    assert all("seed" not in entry and entry["error"] for entry in logged)
    assert DemoDataset(out).seeds == [0, 1, 2] and DemoDataset(out).skipped == []
    assert "skipping bad_nan" in (out / "collect.log").read_text()

    again = _run_import_cli(source, out, "--units", "m")
    assert again.returncode == 3
    repeat = json.loads(again.stdout.strip().splitlines()[-1])
    assert repeat["new_demos"] == 0 and repeat["already_imported"] == 3
    assert len(repeat["skipped"]) == len(broken)
    assert len(read_jsonl(out / REJECTED_LOG)) == len(logged)  # the same errors are not re-logged

    np.save(source / "bad_missing_final" / "final.npy", _clouds(5)["final"])
    fixed = _run_import_cli(source, out, "--units", "m")
    assert fixed.returncode == 3
    fixed_summary = json.loads(fixed.stdout.strip().splitlines()[-1])
    assert fixed_summary["imported"] == [{"source": "bad_missing_final", "seed": 3}]
    assert _seeds_on_disk(out) == [0, 1, 2, 3]


def _file_states(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (out / DEMOS_DIR).iterdir()}


def test_rerun_is_idempotent_and_never_reuses_a_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    source.mkdir()
    for name, seed in (("a", 1), ("c", 2), ("d", 3)):
        _npz_demo(source, f"{name}.npz", _clouds(seed))
    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 0 and [item["seed"] for item in summary["imported"]] == [0, 1, 2]
    states = _file_states(out)

    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 0 and summary["new_demos"] == 0 and summary["already_imported"] == 3
    assert summary["complete"] and summary["changed"] == []
    assert _file_states(out) == states
    assert read_jsonl(out / REJECTED_LOG) == []

    _npz_demo(source, "b.npz", _clouds(7))                  # sorts among the imported ones
    _npz_demo(source, "e.npz", _clouds(8), seed=1)          # seed 1 is taken (c.npz)
    _npz_demo(source, "f.npz", _clouds(9), seed=9)
    _npz_demo(source, "g.npz", _clouds(10), seed=9)         # same seed as f, later in order
    _npz_demo(source, "h.npz", _clouds(11))
    _npz_demo(source, "i.npz", _clouds(12))
    # b.npz comes before f.npz but must not take f's declared seed 9.
    code, summary = _import(capsys, source, out, "--units", "m", "--first-seed", "9")
    assert code == 3
    assert summary["imported"] == [{"source": "b.npz", "seed": 10}, {"source": "f.npz", "seed": 9},
                                   {"source": "h.npz", "seed": 11}, {"source": "i.npz", "seed": 12}]
    problems = {entry["source"]: entry["error"] for entry in summary["skipped"]}
    assert "got 1 (demos/demo_1.hdf5 exists)" in problems["e.npz"]
    assert "got 9 (also declared by f.npz)" in problems["g.npz"]
    assert _seeds_on_disk(out) == [0, 1, 2, 9, 10, 11, 12]
    dataset = DemoDataset(out)
    paths = [dataset.get(seed).scene_params["source_path"] for seed in dataset.seeds]
    assert len(set(paths)) == len(paths) == 7

    _npz_demo(source, "a.npz", _clouds(99))  # changed after import: reported, not re-imported
    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 3 and summary["new_demos"] == 0
    assert summary["changed"] == [{"source": "a.npz", "seed": 0}]
    assert _seeds_on_disk(out) == [0, 1, 2, 9, 10, 11, 12]


def test_interrupted_import_keeps_whole_demos_and_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    source.mkdir()
    for index in range(4):
        _npz_demo(source, f"demo_{index}.npz", _clouds(index))
    real_write = importer.atomic_write_bytes
    calls = []

    def write_then_die(target: Path, payload: bytes) -> Path:
        calls.append(target)
        if len(calls) == 3:
            raise KeyboardInterrupt("signal 15")
        return real_write(target, payload)

    monkeypatch.setattr(importer, "atomic_write_bytes", write_then_die)
    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 130 and summary["interrupted"] and summary["new_demos"] == 2
    assert _seeds_on_disk(out) == [0, 1]
    monkeypatch.setattr(importer, "atomic_write_bytes", real_write)
    stale = out / DEMOS_DIR / f".{demo_file_name(2)}.4242.tmp"
    stale.write_bytes(b"half a demo file")  # what a SIGKILL mid-write leaves

    code, summary = _import(capsys, source, out, "--units", "m")
    assert code == 0 and summary["already_imported"] == 2
    assert summary["imported"] == [{"source": "demo_2.npz", "seed": 2},
                                   {"source": "demo_3.npz", "seed": 3}]
    assert not stale.exists() and DemoDataset(out).skipped == []


def test_units_required_unless_declared_and_tiny_mm_cloud_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    source.mkdir()
    _npz_demo(source, "declared.npz", _clouds(1, scale=MM), units="mm")
    _npz_demo(source, "undeclared.npz", _clouds(2))
    assert main(["import", "--from", str(source), "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert "units (--units): expected m or mm" in error and "['undeclared.npz']" in error
    assert not out.exists()

    (source / "undeclared.npz").unlink()
    _demo_dir(source, "tiny_mm", {f"{role}.npy": cloud for role, cloud in _clouds(3).items()},
              meta={"units": "mm"})
    code, summary = _import(capsys, source, out)
    assert code == 3 and summary["imported"] == [{"source": "declared.npz", "seed": 0}]
    (entry,) = summary["skipped"]
    assert entry["source"] == "tiny_mm" and Path(entry["file"]).name == "initial.npy"
    assert "expected an extent >= 1.0 mm for a cloud in mm" in entry["error"]
    assert "looks like m " in entry["error"]
    record = DemoDataset(out).get(0)
    assert record.scene_params["source_units"] == "mm"
    np.testing.assert_allclose(record.initial_object_cloud, _clouds(1)["initial"],
                               rtol=1e-5, atol=1e-7)


def test_bad_meta_json_and_test_split_seed_range_are_reported(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source, out = tmp_path / "recordings", tmp_path / "dataset"
    clouds = {f"{role}.npy": cloud for role, cloud in _clouds(1).items()}
    _demo_dir(source, "garbled_meta", clouds).joinpath("meta.json").write_text("{units: mm")
    _demo_dir(source, "bad_unit", clouds, meta={"units": "cm"})
    _demo_dir(source, "train_seed", clouds, meta={"seed": 7})
    _demo_dir(source, "ok", clouds)
    code, summary = _import(capsys, source, out, "--units", "m", "--split", "test")
    assert code == 3 and summary["imported"] == [{"source": "ok", "seed": 1_000_000}]
    problems = {entry["source"]: (Path(entry["file"]).name, entry["error"])
                for entry in summary["skipped"]}
    assert problems["garbled_meta"][0] == "meta.json"
    assert "unreadable JSON" in problems["garbled_meta"][1]
    assert problems["bad_unit"] == ("meta.json", "units: expected one of ('m', 'mm'), got 'cm'")
    assert problems["train_seed"][1] == (
        "seed: expected 1000000 <= seed <= 9223372036854775807 for the test split, got 7")


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--from", "{tmp}/missing"], "source_dir (--from): expected an existing directory"),
        (["--from", "{tmp}/empty"], "expected demo sub-directories or .npz files in"),
        (["--from", "{tmp}/rec", "--units", "m", "--first-seed", "1000000"],
         "first_seed (--first-seed): expected 0 <= seed <= 999999 for the train split, got "
         "1000000"),
        (["--from", "{tmp}/rec", "--units", "m", "--split", "test", "--first-seed", "5"],
         "expected 1000000 <= seed <= 9223372036854775807 for the test split, got 5"),
    ],
)
def test_bad_arguments_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arguments: list[str], message: str
) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no demos here")
    (tmp_path / "rec").mkdir()
    _npz_demo(tmp_path / "rec", "a.npz", _clouds(1))
    argv = ["import", "--out", str(tmp_path / "out")]
    argv += [arg.format(tmp=tmp_path) for arg in arguments]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_argparse_errors_incompatible_out_and_misplaced_import(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "rec"
    source.mkdir()
    _npz_demo(source, "a.npz", _clouds(1))
    for argv in (["import", "--out", str(tmp_path / "o")],                      # no --from
                 ["import", "--from", str(source), "--out", str(tmp_path / "o"), "--units", "cm"],
                 ["--out", str(tmp_path / "o"), "import", "--from", str(source)]):
        with pytest.raises(SystemExit) as raised:
            main(argv)
        assert raised.value.code == 2
    errors = capsys.readouterr().err
    assert "the following arguments are required: --from" in errors
    assert "argument --units: invalid choice: 'cm'" in errors
    assert "import: expected as the first argument" in errors

    inside = ["import", "--from", str(source), "--out", str(source / "inside"), "--units", "m"]
    assert main(inside) == 2
    assert "expected a directory outside --from" in capsys.readouterr().err
    out = tmp_path / "out"
    assert _import(capsys, source, out, "--units", "m")[0] == 0
    as_test = ["import", "--from", str(source), "--out", str(out), "--units", "m",
               "--split", "test"]
    assert main(as_test) == 2
    assert "split: stored 'train', requested 'test'" in capsys.readouterr().err
    collected = tmp_path / "collected"
    assert run_cli(collected, demos=1).returncode == 0
    assert main(["import", "--from", str(source), "--out", str(collected), "--units", "m"]) == 2
    expected = "demo_function: stored 'tests.data.synthetic_demo:run_demonstration', requested"
    assert f"{expected} 'import'" in capsys.readouterr().err
