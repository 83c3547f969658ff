"""Zenoh session configuration for services and clients: one builder for both.

A configuration is the json5 file (``services/zenoh_service.json5`` or
``services/zenoh_client.json5`` unless ``config_file`` says otherwise) followed by
``insert_json5`` overrides, in this order: ``listen`` endpoints, ``connect`` endpoints,
then free-form ``key -> json5 value`` overrides. The shipped files make a session that is
reachable from this machine only (loopback listener, multicast scouting and gossip off).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import zenoh

Role = Literal["service", "client"]

SERVICES_DIR = Path(__file__).resolve().parents[2] / "services"
DEFAULT_CONFIG_FILES: dict[str, Path] = {
    "service": SERVICES_DIR / "zenoh_service.json5",
    "client": SERVICES_DIR / "zenoh_client.json5",
}
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_ENDPOINT_PATTERN = re.compile(r"^[a-z0-9]+/\S+$")


class ZenohConfigError(ValueError):
    """A Zenoh configuration file, endpoint or override is invalid."""


def _check_endpoints(endpoints: Sequence[str], what: str) -> list[str]:
    if isinstance(endpoints, str) or not isinstance(endpoints, Sequence):
        raise ZenohConfigError(
            f"{what}: expected a list of endpoints like {DEFAULT_ENDPOINT!r}, got {endpoints!r}"
        )
    checked = []
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or not _ENDPOINT_PATTERN.match(endpoint):
            raise ZenohConfigError(
                f"{what}: expected an endpoint '<proto>/<address>' like {DEFAULT_ENDPOINT!r}, "
                f"got {endpoint!r}"
            )
        checked.append(endpoint)
    return checked


def build_config(
    role: Role,
    *,
    config_file: str | Path | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    overrides: Mapping[str, str] | None = None,
) -> zenoh.Config:
    """Loads the json5 configuration of ``role`` and applies overrides.

    Args:
        role: ``"service"`` or ``"client"``; selects the default file.
        config_file: A json5 file replacing the role's default file.
        listen: Endpoints replacing ``listen/endpoints`` (``[]`` = no listener).
        connect: Endpoints replacing ``connect/endpoints``.
        overrides: Zenoh config key (``/``-separated, e.g. ``"scouting/gossip/enabled"``)
            to a json5 value string (e.g. ``"true"``), applied last.

    Returns:
        The configuration, ready for ``zenoh.open``.

    Raises:
        ZenohConfigError: If the file is missing or unparsable, or an endpoint or override
            is invalid.
    """
    if role not in DEFAULT_CONFIG_FILES:
        raise ZenohConfigError(f"role: expected 'service' or 'client', got {role!r}")
    path = Path(config_file) if config_file is not None else DEFAULT_CONFIG_FILES[role]
    if not path.is_file():
        raise ZenohConfigError(f"config_file: expected an existing json5 file, got {str(path)!r}")
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as error:
        raise ZenohConfigError(
            f"config_file {str(path)!r}: expected valid Zenoh json5, got error: {error}"
        ) from None
    if listen is not None:
        _insert(config, "listen/endpoints", json.dumps(_check_endpoints(listen, "listen")))
    if connect is not None:
        _insert(config, "connect/endpoints", json.dumps(_check_endpoints(connect, "connect")))
    for key, value in (overrides or {}).items():
        _insert(config, key, value)
    return config


def _insert(config: zenoh.Config, key: str, value: str) -> None:
    if not isinstance(key, str) or not key or not isinstance(value, str):
        raise ZenohConfigError(
            f"override: expected str key and json5 str value, got {key!r}: {value!r}"
        )
    try:
        config.insert_json5(key, value)
    except zenoh.ZError as error:
        raise ZenohConfigError(f"override {key}={value}: rejected by Zenoh: {error}") from None


def parse_override(text: str) -> tuple[str, str]:
    """Parses a ``KEY:VALUE`` command-line override (value in json5).

    Args:
        text: E.g. ``"scouting/gossip/enabled:true"``.

    Returns:
        ``(key, value)``.

    Raises:
        ZenohConfigError: If there is no ``:`` separator or the key is empty.
    """
    key, separator, value = text.partition(":")
    if not separator or not key or not value:
        raise ZenohConfigError(
            f"--cfg: expected KEY:VALUE (e.g. 'scouting/gossip/enabled:false'), got {text!r}"
        )
    return key, value


def describe_config(config: zenoh.Config) -> dict[str, object]:
    """The security-relevant settings of ``config`` as plain JSON values.

    Args:
        config: A Zenoh configuration.

    Returns:
        ``{"mode", "listen", "connect", "multicast_scouting", "gossip"}``; ``listen`` is the
        effective listener list for the mode (Zenoh's per-mode defaults resolved).
    """
    mode = json.loads(config.get_json("mode")) or "peer"
    listen = json.loads(config.get_json("listen/endpoints"))
    if isinstance(listen, dict):  # per-mode defaults {"router": [...], "peer": [...]}
        listen = listen.get(mode, [])
    connect = json.loads(config.get_json("connect/endpoints"))
    if isinstance(connect, dict):
        connect = connect.get(mode, [])
    multicast = json.loads(config.get_json("scouting/multicast/enabled"))
    gossip = json.loads(config.get_json("scouting/gossip/enabled"))
    return {
        "mode": mode,
        "listen": listen,
        "connect": connect,
        # Zenoh enables both when unset (null).
        "multicast_scouting": True if multicast is None else bool(multicast),
        "gossip": True if gossip is None else bool(gossip),
    }
