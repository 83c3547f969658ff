"""Key expressions of the defgoal services and their liveliness tokens.

* service: ``defgoal/<task>/<service>`` (``KEY_PREFIX``, one of ``TASK_NAMES``, one of
  :data:`SERVICES`);
* liveliness token: ``defgoal/@live/<task>/<service>/<instance>`` (``LIVELINESS_CHUNK``;
  ``<instance>`` is the serving Zenoh session's id, so that every instance of a service is
  visible). Query ``defgoal/@live/<task>/<service>/**`` (:func:`liveliness_query`) to find
  the instances of one service; it also matches tokens without the instance chunk.
"""

from __future__ import annotations

from defgoal_sys.constants import KEY_PREFIX, LIVELINESS_CHUNK, SERVICES
from defgoal_sys.tasks.registry import TASK_NAMES

LIVELINESS_QUERY = f"{KEY_PREFIX}/{LIVELINESS_CHUNK}/**"


def check_task_and_service(task: str, service: str) -> None:
    """Raises ``ValueError`` naming the allowed values if either name is unknown.

    Args:
        task: Task name, one of ``TASK_NAMES``.
        service: Service name, one of :data:`SERVICES`.
    """
    if task not in TASK_NAMES:
        raise ValueError(f"task: expected one of {TASK_NAMES}, got {task!r}")
    if service not in SERVICES:
        raise ValueError(f"service: expected one of {SERVICES}, got {service!r}")


def service_key(task: str, service: str) -> str:
    """The key expression ``defgoal/<task>/<service>`` of one service.

    Raises:
        ValueError: If ``task`` or ``service`` is unknown.
    """
    check_task_and_service(task, service)
    return f"{KEY_PREFIX}/{task}/{service}"


def liveliness_key(task: str, service: str, instance: str | None = None) -> str:
    """The liveliness token key ``defgoal/@live/<task>/<service>[/<instance>]``.

    Args:
        task: One of ``TASK_NAMES``.
        service: One of :data:`SERVICES`.
        instance: The serving session's id (servers always give it), or ``None`` for the
            service's prefix.

    Raises:
        ValueError: If ``task`` or ``service`` is unknown, or ``instance`` is not one chunk
            of ``[A-Za-z0-9_.-]``.
    """
    check_task_and_service(task, service)
    key = f"{KEY_PREFIX}/{LIVELINESS_CHUNK}/{task}/{service}"
    if instance is None:
        return key
    if not instance or not all(char.isalnum() or char in "_.-" for char in instance):
        raise ValueError(f"instance: expected one key chunk of [A-Za-z0-9_.-], got {instance!r}")
    return f"{key}/{instance}"


def liveliness_query(task: str, service: str) -> str:
    """``defgoal/@live/<task>/<service>/**``: every instance's token of one service."""
    return f"{liveliness_key(task, service)}/**"


def parse_liveliness_key(key: str) -> tuple[str, str] | None:
    """``(task, service)`` of a liveliness key, or ``None`` if it is not one of ours."""
    parsed = parse_liveliness_instance(key)
    return None if parsed is None else parsed[:2]


def parse_liveliness_instance(key: str) -> tuple[str, str, str] | None:
    """``(task, service, instance)`` of a liveliness key (``instance`` is ``""`` for a
    token without the instance chunk), or ``None`` if it is not one of ours."""
    parts = key.split("/")
    if len(parts) not in (4, 5) or parts[0] != KEY_PREFIX or parts[1] != LIVELINESS_CHUNK:
        return None
    task, service = parts[2], parts[3]
    if task not in TASK_NAMES or service not in SERVICES:
        return None
    return task, service, parts[4] if len(parts) == 5 else ""
