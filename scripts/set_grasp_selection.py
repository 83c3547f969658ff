"""Re-stores a dense-predictor checkpoint with another grasp-selection mode, weights unchanged.

The mode (``DensePredictorConfig.grasp_selection``: argmax, weighted or region) is how the
pipeline reads each grasp point off the per-point probabilities; it is post-processing, so
changing it needs no retraining. The checkpoint is rewritten atomically with the same
weights (same weights digest) and ``extra``; its run record (``<stem>.json``, when present)
gets the new value in ``config.grasp_selection`` and a ``grasp_selection_history`` entry.

Usage (from the repository root)::

    .venv/bin/python scripts/set_grasp_selection.py models/checkpoints/wrapping_dense_predictor.pt region
"""

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

from defgoal_sys.nets.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from defgoal_sys.nets.dense_predictor import GRASP_MODES, DensePredictor

LOGGER = logging.getLogger("set_grasp_selection")


def set_grasp_selection(path: Path, mode: str) -> str:
    """Rewrites ``path`` with ``grasp_selection = mode``; returns the previous mode.

    Raises:
        CheckpointError: If ``path`` is not a valid dense-predictor checkpoint.
        ConfigError: If ``mode`` is not one of :data:`GRASP_MODES`.
    """
    model, config, extra = load_checkpoint(path, "dense_predictor")
    previous = config.grasp_selection
    new_config = dataclasses.replace(config, grasp_selection=mode)
    restored = DensePredictor(new_config)
    restored.load_state_dict(model.state_dict())
    save_checkpoint(path, restored.eval(), new_config, extra=extra)
    record = path.with_suffix(".json")
    if record.is_file():
        run = json.loads(record.read_text(encoding="utf-8"))
        run.setdefault("config", {})["grasp_selection"] = mode
        run.setdefault("grasp_selection_history", []).append({"from": previous, "to": mode})
        temporary = record.with_name(f".{record.name}.{os.getpid()}.tmp")
        temporary.write_text(json.dumps(run, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(temporary, record)
    return previous


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit 2 on a bad file or mode."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("mode", choices=GRASP_MODES)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        previous = set_grasp_selection(args.checkpoint, args.mode)
    except (CheckpointError, OSError) as error:
        LOGGER.error("%s", error)
        return 2
    LOGGER.info("%s: grasp_selection %s -> %s (weights unchanged)", args.checkpoint, previous, args.mode)
    return 0


if __name__ == "__main__":
    sys.exit(main())
