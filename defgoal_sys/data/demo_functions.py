"""Task name -> demonstration function, and resolution of ``"module:function"`` paths.

A demonstration function has the signature::

    fn(seed: int, *, scenario_path: str | None = None, overrides: dict | None = None)
        -> defgoal_sys.data.record.DemoRecord

It may raise; the collector logs the traceback into the dataset's failure log.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable

from defgoal_sys.data.record import DemoRecord

DemoFunction = Callable[..., DemoRecord]

DEMO_FUNCTIONS: dict[str, str] = {
    "retraction": "defgoal_sys.data.demonstrations:run_retraction_demonstration",
    # Context = a human hand's partial view; the hand's pose sets the goal.
    "hand_retraction": "defgoal_sys.data.demonstrations:run_hand_retraction_demonstration",
    # Two PSMs wrap a tissue round a cylinder; kept when coverage >= 95 %.
    "wrapping": "defgoal_sys.data.demonstrations:run_wrapping_demonstration",
    # Random tool paths with recorded clouds: DeformerNet training data.
    "servo": "defgoal_sys.data.demonstrations:run_servo_demonstration",
    # The same for the two wrapping PSMs (also: task servo with --scenario diagrams/wrapping.yaml).
    "wrapping_servo": "defgoal_sys.data.demonstrations:run_wrapping_servo_demonstration",
    # The shipped loop run to the demonstrated shape of a training scene, every step recorded:
    # on-policy DeformerNet data in the servo record format (any task's --scenario).
    "servo_correction": "defgoal_sys.data.corrections:run_correction_demonstration",
}
# Where the registered functions lived before: datasets name them in meta.json and
# ``--demo-fn`` may too; both still mean the same function.
MOVED_DEMO_FUNCTIONS: dict[str, str] = {
    "defgoal_sys.tasks.retraction:run_demonstration": DEMO_FUNCTIONS["retraction"],
    "defgoal_sys.tasks.hand_retraction:run_demonstration": DEMO_FUNCTIONS["hand_retraction"],
    "defgoal_sys.tasks.wrapping:run_demonstration": DEMO_FUNCTIONS["wrapping"],
    "defgoal_sys.tasks.retraction:run_servo_demonstration": DEMO_FUNCTIONS["servo"],
    "defgoal_sys.tasks.wrapping:run_servo_demonstration": DEMO_FUNCTIONS["wrapping_servo"],
}

_PATH_PATTERN = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


class UnknownTaskError(ValueError):
    """Neither a registered task name nor an importable ``module:function`` path."""


def demo_function_path(task_or_path: str) -> str:
    """The ``"module:function"`` path for a registered task name or an explicit path.

    Args:
        task_or_path: ``"retraction"`` or e.g. ``"my.module:my_demo"``.

    Returns:
        The path string (a path of :data:`MOVED_DEMO_FUNCTIONS` gives the current one).

    Raises:
        UnknownTaskError: If the argument is neither registered nor path-shaped.
    """
    if not isinstance(task_or_path, str):
        raise UnknownTaskError(
            f"task_or_path: expected a str, got {type(task_or_path).__name__}"
        )
    if task_or_path in DEMO_FUNCTIONS:
        return DEMO_FUNCTIONS[task_or_path]
    if _PATH_PATTERN.match(task_or_path):
        return current_demo_function_path(task_or_path)
    raise UnknownTaskError(
        f"task: expected a registered task {sorted(DEMO_FUNCTIONS)} or a 'module:function' "
        f"path, got {task_or_path!r}"
    )


def current_demo_function_path(path: str) -> str:
    """``path`` itself, or where the function it names lives now (:data:`MOVED_DEMO_FUNCTIONS`)."""
    return MOVED_DEMO_FUNCTIONS.get(path, path)


def resolve_demo_function(task_or_path: str) -> DemoFunction:
    """Imports and returns the demonstration function of a task name or path.

    Args:
        task_or_path: A key of :data:`DEMO_FUNCTIONS` or a ``"module:function"`` path.

    Returns:
        The callable.

    Raises:
        UnknownTaskError: If the name is unknown, the module cannot be imported, or it has
            no such callable attribute (the message says which).
    """
    path = demo_function_path(task_or_path)
    module_name, function_name = path.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        raise UnknownTaskError(
            f"demo function {path!r}: expected an importable module {module_name!r}, "
            f"got {error}"
        ) from error
    function = getattr(module, function_name, None)
    if not callable(function):
        raise UnknownTaskError(
            f"demo function {path!r}: expected a callable {function_name!r} in module "
            f"{module_name!r}, got {type(function).__name__}"
        )
    return function
