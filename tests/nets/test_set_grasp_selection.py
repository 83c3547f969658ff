"""``scripts/set_grasp_selection.py``: the mode changes, the weights and extras do not."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.nets.checkpoint import load_checkpoint, save_checkpoint, weights_digest
from defgoal_sys.nets.dense_predictor import DensePredictor, DensePredictorConfig, GraspPipeline
from defgoal_sys.nets.synthetic import make_grasp_dataset

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "set_grasp_selection.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          cwd=REPO, check=False)


def test_restores_the_same_weights_with_the_new_default_mode(tmp_path: Path) -> None:
    config = DensePredictorConfig.for_num_points(64, num_arms=2, grasp_neighbours=6, seed=3)
    model = DensePredictor(config).eval()
    path = tmp_path / "wrapping_dense_predictor.pt"
    save_checkpoint(path, model, config, extra={"step": 7})
    path.with_suffix(".json").write_text(json.dumps({"config": config.to_dict(), "steps": 7}))
    data = make_grasp_dataset(1, 64, seed=0)
    current, goal = data[BATCH_CURRENT][0], data[BATCH_GOAL][0]
    before = GraspPipeline(model)
    assert _run(str(path), "region").returncode == 0
    restored, restored_config, extra = load_checkpoint(path, "dense_predictor")
    assert restored_config.grasp_selection == "region" and extra["step"] == 7
    assert weights_digest(restored.state_dict()) == weights_digest(model.state_dict())
    after = GraspPipeline(restored)
    np.testing.assert_array_equal(after.predict(current, goal), before.predict(current, goal, mode="region"))
    with torch.no_grad():
        torch.testing.assert_close(restored(torch.from_numpy(current)[None], torch.from_numpy(goal)[None]),
                                   model(torch.from_numpy(current)[None], torch.from_numpy(goal)[None]))
    run = json.loads(path.with_suffix(".json").read_text())
    assert run["config"]["grasp_selection"] == "region"
    assert run["grasp_selection_history"] == [{"from": "argmax", "to": "region"}] and run["steps"] == 7


def test_a_bad_file_or_mode_exits_2_or_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "not_a_checkpoint.pt"
    bogus.write_bytes(b"not a torch file")
    result = _run(str(bogus), "region")
    assert result.returncode == 2 and "not_a_checkpoint.pt" in result.stderr
    assert bogus.read_bytes() == b"not a torch file"
    result = _run(str(bogus), "mean")
    assert result.returncode == 2 and "invalid choice: 'mean'" in result.stderr
