"""How much a DefGoalNet's layers vary between inputs: a collapse probe.

    .venv/bin/python bench/goal_feature_spread.py CHECKPOINT.pt --data DATASET [--demos 24]

Runs the checkpoint on the first ``--demos`` successful demos of a dataset (their initial
and context clouds, as in training) and prints one JSON line per layer output (the two
encoders' vectors, each decoder block): the median over channels of the channel's standard
deviation across samples (``std_over_samples``), the median over samples of the standard
deviation across one sample's channels (``std_over_channels``), and the share of channels
that are zero for every sample (``dead_fraction``). A last line gives the predicted goals'
per-coordinate standard deviation across samples (normalised frame). A network that
answers every input alike has ``std_over_samples`` far below ``std_over_channels``.
"""

import argparse
import json
import sys

import torch

from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.datasets import GoalDataset


def _spread(values: torch.Tensor) -> dict[str, float]:
    flat = values.reshape(values.shape[0], -1).double()
    return {"std_over_samples": float(flat.std(0).median()), "std_over_channels": float(flat.std(1).median()),
            "dead_fraction": float((flat.abs().amax(0) == 0).double().mean())}


def main(argv: list[str] | None = None) -> int:
    """Prints the JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="demo dataset directory")
    parser.add_argument("--demos", type=int, default=24, help="successful demos to run (>= 2)")
    args = parser.parse_args(argv)
    if args.demos < 2:
        parser.error(f"--demos: expected >= 2, got {args.demos}")
    torch.set_num_threads(1)
    model, config, _ = load_checkpoint(args.checkpoint, "defgoalnet")
    model.eval()
    dataset = DemoDataset(args.data)
    seeds = dataset.successful_seeds[: args.demos]
    if len(seeds) < 2:
        parser.error(f"--data: expected >= 2 successful demos, got {len(seeds)}")
    samples = GoalDataset.from_arrays(dataset.goal_training_arrays(seeds, config.num_points), config.num_points)
    outputs = {}
    layers = {"current_encoder": model.current_encoder, "context_encoder": model.context_encoder,
              **{f"decoder_block_{i}": block for i, block in enumerate(model.decoder_hidden)}}
    def keep(name):
        return lambda _module, _inputs, output: outputs.__setitem__(name, output.detach())

    handles = [module.register_forward_hook(keep(name)) for name, module in layers.items()]
    with torch.no_grad():
        goals = model(samples.current, samples.context)
    for handle in handles:
        handle.remove()
    for name in layers:
        print(json.dumps({"checkpoint": args.checkpoint, "layer": name, "samples": len(seeds), **_spread(outputs[name])}))
    print(json.dumps({"checkpoint": args.checkpoint, "layer": "goal", "samples": len(seeds),
                      "goal_std_over_samples": float(goals.reshape(len(seeds), -1).double().std(0).mean())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
