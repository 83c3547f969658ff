"""Crash-safe file primitives: atomic whole-file writes and line-atomic JSONL appends.

A SIGKILL (or power loss) at any instant leaves either the old state or the new one:
files are written to a temporary sibling, flushed and fsynced, renamed over the target
with ``os.replace`` and the directory is fsynced so the rename itself is durable. JSONL
logs are appended one complete line per ``write`` call; a reader tolerates a torn last
line (only possible on power loss), and a writer first terminates such a line.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

TMP_SUFFIX = ".tmp"


def fsync_directory(directory: str | Path) -> None:
    """Makes the directory entries (creations, renames) of ``directory`` durable."""
    descriptor = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def temporary_path_for(target: Path) -> Path:
    """The temporary sibling used while writing ``target``: ``.<name>.<pid>.tmp``."""
    return target.with_name(f".{target.name}.{os.getpid()}{TMP_SUFFIX}")


def atomic_write_bytes(target: str | Path, payload: bytes) -> Path:
    """Writes ``payload`` to ``target`` so that readers see all of it or nothing.

    Args:
        target: Final path; its directory must exist. An existing file is replaced.
        payload: The complete file content.

    Returns:
        ``target`` as a Path.
    """
    target = Path(target)
    temporary = temporary_path_for(target)
    try:
        with open(temporary, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_directory(target.parent)
    return target


def atomic_write_json(target: str | Path, value: Any) -> Path:
    """Atomically writes ``value`` as indented JSON (see :func:`atomic_write_bytes`)."""
    text = json.dumps(value, indent=2, sort_keys=True, allow_nan=False) + "\n"
    return atomic_write_bytes(target, text.encode("utf-8"))


class JsonlAppender:
    """Appends JSON objects to a log file, one complete, fsynced line per record.

    Only one process may append to a given file (the collector holds a directory lock).
    """

    def __init__(self, path: str | Path) -> None:
        """Opens (creating if needed) ``path`` for appending.

        Args:
            path: The ``.jsonl`` file.
        """
        self.path = Path(path)
        created = not self.path.exists()
        self._descriptor = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._needs_newline = not created and _ends_without_newline(self.path)
        if created:
            fsync_directory(self.path.parent)

    def append(self, value: dict[str, Any]) -> None:
        """Appends ``value`` as one JSON line and fsyncs it.

        Args:
            value: A JSON-serialisable dict.
        """
        line = json.dumps(value, sort_keys=True, allow_nan=False) + "\n"
        if self._needs_newline:
            line = "\n" + line
            self._needs_newline = False
        os.write(self._descriptor, line.encode("utf-8"))
        os.fsync(self._descriptor)

    def close(self) -> None:
        """Closes the file (idempotent)."""
        if self._descriptor >= 0:
            os.close(self._descriptor)
            self._descriptor = -1

    def __enter__(self) -> JsonlAppender:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _ends_without_newline(path: Path) -> bool:
    """True if ``path`` is non-empty and its last byte is not a newline (a torn line)."""
    with open(path, "rb") as handle:
        handle.seek(0, os.SEEK_END)
        if handle.tell() == 0:
            return False
        handle.seek(-1, os.SEEK_END)
        return handle.read(1) != b"\n"


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Reads a JSONL log written by :class:`JsonlAppender`, skipping damaged lines.

    Args:
        path: The ``.jsonl`` file; a missing file reads as empty.

    Returns:
        The decoded objects (lines that are not JSON objects are logged as warnings, naming
        the file and line, and skipped).
    """
    path = Path(path)
    if not path.exists():
        return []
    records = []
    with open(path, "rb") as handle:
        for line_number, raw in enumerate(handle, start=1):
            if not raw.strip():
                continue
            try:
                value = json.loads(raw)
            except (UnicodeDecodeError, json.JSONDecodeError) as error:
                logger.warning("%s:%d: skipping damaged line (%s)", path, line_number, error)
                continue
            if not isinstance(value, dict):
                logger.warning("%s:%d: skipping line that is not a JSON object", path, line_number)
                continue
            records.append(value)
    return records
