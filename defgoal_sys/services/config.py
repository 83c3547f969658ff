"""Zenoh session configuration for services and clients: one builder for both.

A configuration is the json5 file (``services/zenoh_service.json5`` or
``services/zenoh_client.json5`` unless ``config_file`` says otherwise) followed by
``insert_json5`` overrides, in this order: ``listen`` endpoints, ``connect`` endpoints,
then free-form ``key -> json5 value`` overrides. The shipped files make a session that is
reachable from this machine only (loopback listener, multicast scouting and gossip off).
"""

from __future__ import annotations

import json
import os
import re
import socket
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

_ENDPOINT_PATTERN = re.compile(r"^[a-z0-9-]+/\S+$")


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
        ``{"mode", "listen", "listen_configured", "connect", "mtls", "multicast_scouting",
        "gossip"}``; ``listen`` is the effective listener list for the mode (Zenoh's
        per-mode defaults resolved; ``listen_configured`` is false when those defaults
        apply because no listen endpoint was configured), ``mtls`` whether TLS links
        require client certificates.
    """
    mode = json.loads(config.get_json("mode")) or "peer"
    listen = json.loads(config.get_json("listen/endpoints"))
    raw_listen_is_default = isinstance(listen, dict)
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
        "listen_configured": not raw_listen_is_default,
        "connect": connect,
        "mtls": bool(json.loads(config.get_json("transport/link/tls/enable_mtls"))),
        # Zenoh enables both when unset (null).
        "multicast_scouting": True if multicast is None else bool(multicast),
        "gossip": True if gossip is None else bool(gossip),
    }


# --------------------------------------------------------------------------- exposure

_LOOPBACK_HOSTS = {"localhost", "::1", "[::1]"}
_HOST_PORT = re.compile(r"^(?P<host>\[[^\]]*\]|[^:/#?]*):(?P<port>\d+)")


def split_endpoint(endpoint: str) -> tuple[str, str, int | None]:
    """``(protocol, host, port)`` of ``proto/host:port[#config]``; ``port`` is ``None`` for
    endpoints without one (e.g. ``unixsock-stream/<path>``).

    Args:
        endpoint: A Zenoh endpoint such as ``tcp/127.0.0.1:7447`` or ``tls/[::]:0``.
    """
    protocol, _, rest = endpoint.partition("/")
    match = _HOST_PORT.match(rest)
    if match is None:
        return protocol, rest.split("#", 1)[0], None
    return protocol, match["host"], int(match["port"])


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (as written in an endpoint) names the loopback interface only."""
    bare = host.strip("[]").lower()
    return host.lower() in _LOOPBACK_HOSTS or bare == "::1" or bare.startswith("127.")


def is_local_only(endpoint: str) -> bool:
    """Whether a listener on ``endpoint`` is unreachable from other machines: loopback
    hosts, and Unix sockets (``unixsock-stream``, ``unixpipe``)."""
    protocol, host, _port = split_endpoint(endpoint)
    return protocol.startswith("unix") or is_loopback_host(host)


def listening_tcp_sockets(pid: str = "self") -> list[tuple[str, int]]:
    """``(address, port)`` of every listening TCP socket of process ``pid``, IPv6
    addresses in brackets (Linux ``/proc``; empty elsewhere)."""
    try:
        inodes = set()
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        found = []
        for table, ipv6 in (("tcp", False), ("tcp6", True)):
            path = Path(f"/proc/{pid}/net/{table}")
            if not path.is_file():
                continue
            for line in path.read_text().splitlines()[1:]:
                fields = line.split()
                if len(fields) < 10 or fields[3] != "0A" or fields[9] not in inodes:
                    continue  # 0A = LISTEN
                address_hex, port_hex = fields[1].split(":")
                found.append((_proc_address(address_hex, ipv6), int(port_hex, 16)))
        return found
    except OSError:
        return []


def _proc_address(text: str, ipv6: bool) -> str:
    raw = bytes.fromhex(text)
    # /proc prints each 32-bit word in host (little-endian) order.
    raw = b"".join(raw[index : index + 4][::-1] for index in range(0, len(raw), 4))
    family = socket.AF_INET6 if ipv6 else socket.AF_INET
    address = socket.inet_ntop(family, raw)
    return f"[{address}]" if ipv6 else address


def bound_endpoints(
    configured: Sequence[str], sockets: Sequence[tuple[str, int]] | None = None
) -> list[str]:
    """The configured listen endpoints with port 0 replaced by the port actually bound.

    Args:
        configured: Listen endpoints as configured (``tcp/[::]:0``, ``tls/127.0.0.1:0`` ...).
        sockets: Listening ``(address, port)`` pairs of this process (default: read from
            ``/proc``).

    Returns:
        One endpoint per configured one, in order; an endpoint whose port 0 cannot be
        matched to a socket (non-TCP transports, no ``/proc``) is returned unchanged.
    """
    sockets = listening_tcp_sockets() if sockets is None else sockets
    taken = {port for endpoint in configured if (port := split_endpoint(endpoint)[2])}
    resolved = []
    for endpoint in configured:
        protocol, host, port = split_endpoint(endpoint)
        if port == 0 and protocol in ("tcp", "tls", "ws"):
            wanted = _normal_host(host)
            for address, candidate in sockets:
                if candidate not in taken and _normal_host(address) == wanted:
                    taken.add(candidate)
                    endpoint = endpoint.replace(f"{host}:0", f"{host}:{candidate}", 1)
                    break
        resolved.append(endpoint)
    return resolved


def _normal_host(host: str) -> str:
    bare = host.strip("[]").lower()
    if bare == "localhost":
        return "127.0.0.1"
    try:
        return socket.inet_ntop(socket.AF_INET6, socket.inet_pton(socket.AF_INET6, bare))
    except OSError:
        return bare


def exposure_warnings(summary: Mapping[str, object], listen: Sequence[str]) -> list[str]:
    """What makes a session reachable or visible beyond this machine, one sentence each.

    Args:
        summary: :func:`describe_config` of the session's configuration.
        listen: The listen endpoints (e.g. :func:`bound_endpoints`).

    Returns:
        Empty for the shipped loopback-only configuration.
    """
    warnings = []
    configured = summary.get("listen_configured", True)
    for endpoint in listen:
        if is_local_only(endpoint):
            continue
        protocol, host, _port = split_endpoint(endpoint)
        origin = "" if configured else " (no listen endpoint configured: Zenoh's default)"
        guard = (
            "only clients with a certificate from the configured CA can connect (mutual TLS)"
            if protocol == "tls" and summary.get("mtls")
            else "requests carry no authentication; use mutual TLS (services/README.md)"
        )
        warnings.append(
            f"listening on {endpoint}{origin}: reachable from other machines on {host}; {guard}"
        )
    if summary.get("multicast_scouting"):
        warnings.append(
            "multicast scouting is on (scouting/multicast/enabled): this service announces "
            "itself to, and connects to peers found on, the local network"
        )
    if summary.get("gossip"):
        warnings.append(
            "gossip scouting is on (scouting/gossip/enabled): peers learn of this service "
            "through other peers"
        )
    return warnings


def check_tls(config: zenoh.Config) -> None:
    """Refuses, with what to set, a ``tls/`` listener that lacks its key or certificate,
    and mutual TLS without the CA that client certificates are checked against.

    Raises:
        ZenohConfigError: Naming the missing ``transport/link/tls/...`` settings.
    """
    summary = describe_config(config)
    tls = json.loads(config.get_json("transport/link/tls")) or {}
    listeners = [endpoint for endpoint in summary["listen"] if endpoint.startswith("tls/")]
    if listeners:
        missing = [key for key in ("listen_private_key", "listen_certificate") if not tls.get(key)]
        if tls.get("enable_mtls") and not tls.get("root_ca_certificate"):
            missing.append("root_ca_certificate")
        if missing:
            settings = ", ".join(f"transport/link/tls/{key}" for key in missing)
            raise ZenohConfigError(
                f"listen {listeners}: a TLS listener needs {settings} (file paths); use "
                "services/zenoh_service_tls.json5 (see services/README.md, 'Mutual TLS'), "
                "or --cfg KEY:VALUE for each"
            )
    for key in ("listen_private_key", "listen_certificate", "root_ca_certificate",
                "connect_private_key", "connect_certificate"):
        value = tls.get(key)
        if value and not Path(value).is_file():
            raise ZenohConfigError(
                f"transport/link/tls/{key}: expected an existing file, got {value!r}"
            )
