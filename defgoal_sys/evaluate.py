"""``python -m defgoal_sys.evaluate {goal,retraction} ...``: evaluations on held-out data.

* ``goal``: DefGoalNet's goal error (Chamfer, both forms, and EMD) per training-set size,
  beside the mean-goal and nearest-neighbour-demo baselines.
* ``retraction``: the closed loop (DefGoalNet + dense predictor + DeformerNet) on the 100
  held-out configurations; success percentage per goal model, oracle and demonstrator
  (``--task hand_retraction``: the hand task, plus the distance to the demonstrated goal).
* ``wrapping``: the bimanual closed loop on the held-out wrapping configurations; coverage
  per goal model, oracle and demonstrator (= ``retraction --task wrapping``).
"""

import sys


def main(argv: list[str] | None = None) -> int:
    """Dispatches to the evaluation named by the first argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"goal": "defgoal_sys.evaluation.goal", "retraction": "defgoal_sys.evaluation.closed_loop",
                "wrapping": "defgoal_sys.evaluation.closed_loop"}
    if not argv or argv[0] not in commands:
        print(f"usage: python -m defgoal_sys.evaluate {{{','.join(commands)}}} [options]", file=sys.stderr)
        return 2
    import importlib

    if argv[0] == "wrapping":
        if "--task" in argv[1:]:
            print("error: evaluate wrapping: expected no --task (it is wrapping), got one", file=sys.stderr)
            return 2
        return importlib.import_module(commands["wrapping"]).main(["--task", "wrapping", *argv[1:]])
    return importlib.import_module(commands[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
