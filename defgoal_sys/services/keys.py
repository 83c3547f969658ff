"""Key expressions of the defgoal services and their liveliness tokens.

* service: ``defgoal/<task>/<service>`` (``KEY_PREFIX``, one of ``TASKS``, one of
  :data:`SERVICES`);
* liveliness token: ``defgoal/@live/<task>/<service>`` (``LIVELINESS_CHUNK``).
"""

from __future__ import annotations

from defgoal_sys.constants import (
    KEY_PREFIX,
    LIVELINESS_CHUNK,
    SERVICE_ACTION,
    SERVICE_GOAL,
    SERVICE_GRASP_POINT,
    TASKS,
)

SERVICES = (SERVICE_GOAL, SERVICE_ACTION, SERVICE_GRASP_POINT)
LIVELINESS_QUERY = f"{KEY_PREFIX}/{LIVELINESS_CHUNK}/**"


def check_task_and_service(task: str, service: str) -> None:
    """Raises ``ValueError`` naming the allowed values if either name is unknown.

    Args:
        task: Task name, one of ``TASKS``.
        service: Service name, one of :data:`SERVICES`.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    if service not in SERVICES:
        raise ValueError(f"service: expected one of {SERVICES}, got {service!r}")


def service_key(task: str, service: str) -> str:
    """The key expression ``defgoal/<task>/<service>`` of one service.

    Raises:
        ValueError: If ``task`` or ``service`` is unknown.
    """
    check_task_and_service(task, service)
    return f"{KEY_PREFIX}/{task}/{service}"


def liveliness_key(task: str, service: str) -> str:
    """The liveliness token key ``defgoal/@live/<task>/<service>``.

    Raises:
        ValueError: If ``task`` or ``service`` is unknown.
    """
    check_task_and_service(task, service)
    return f"{KEY_PREFIX}/{LIVELINESS_CHUNK}/{task}/{service}"


def parse_liveliness_key(key: str) -> tuple[str, str] | None:
    """``(task, service)`` of a liveliness key, or ``None`` if it is not one of ours."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != KEY_PREFIX or parts[1] != LIVELINESS_CHUNK:
        return None
    task, service = parts[2], parts[3]
    if task not in TASKS or service not in SERVICES:
        return None
    return task, service
