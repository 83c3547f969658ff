"""``python -m defgoal_sys.evaluate {goal,retraction} ...``: evaluations on held-out data.

* ``goal``: DefGoalNet's goal error (Chamfer, both forms, and EMD) per training-set size,
  beside the mean-goal and nearest-neighbour-demo baselines.
* ``retraction``: the closed loop (DefGoalNet + dense predictor + DeformerNet) on the 100
  held-out configurations; success percentage per goal model, oracle and demonstrator
  (``--task hand_retraction``: the hand task, plus the distance to the demonstrated goal).
"""

import sys


def main(argv: list[str] | None = None) -> int:
    """Dispatches to the evaluation named by the first argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"goal": "defgoal_sys.evaluation.goal", "retraction": "defgoal_sys.evaluation.closed_loop"}
    if not argv or argv[0] not in commands:
        print(f"usage: python -m defgoal_sys.evaluate {{{','.join(commands)}}} [options]", file=sys.stderr)
        return 2
    import importlib

    return importlib.import_module(commands[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
