"""``python -m defgoal_sys.evaluate {goal,retraction,wrapping} ...``: evaluations on held-out data.

* ``goal``: DefGoalNet's goal error (Chamfer, both forms, and EMD) per training-set size,
  beside the mean-goal and nearest-neighbour-demo baselines.
* ``retraction``: the closed loop (DefGoalNet + dense predictor + DeformerNet) on the 100
  held-out configurations; per variant (goal models, oracle, mean_goal, nearest_demo,
  wrong_context, constant_push, demonstrator) the success percentage and the final cloud's
  distance to the demonstrated shape (mm), ordered by it (``--task hand_retraction``: the
  hand task).
* ``wrapping``: the bimanual closed loop on the held-out wrapping configurations; the same
  with coverage (= ``retraction --task wrapping``).

``python -m defgoal_sys.evaluate COMMAND --help`` lists each command's options.
"""

import sys


def main(argv: list[str] | None = None) -> int:
    """Dispatches to the evaluation named by the first argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"goal": "defgoal_sys.evaluation.goal", "retraction": "defgoal_sys.evaluation.closed_loop",
                "wrapping": "defgoal_sys.evaluation.closed_loop"}
    usage = f"usage: python -m defgoal_sys.evaluate {{{','.join(commands)}}} [options]"
    if argv[:1] in (["-h"], ["--help"]):
        summary = __doc__.split(":", 1)[1].strip()
        print(f"{usage}\n\n{summary[0].upper()}{summary[1:]}")
        return 0
    if not argv or argv[0] not in commands:
        print(usage, file=sys.stderr)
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
