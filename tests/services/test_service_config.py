"""Session configuration: the shipped defaults are loopback-only with multicast scouting and
gossip off, overrides apply in order, bad input is rejected, and a real session opened from
the defaults is reachable on 127.0.0.1 but not on the machine's other addresses."""

from __future__ import annotations

import json
import re
import socket
import time
from pathlib import Path

import pytest
import zenoh

from defgoal_sys.services.config import (
    DEFAULT_CONFIG_FILES,
    ZenohConfigError,
    build_config,
    describe_config,
    parse_override,
)
from defgoal_sys.visualization import listening_addresses


def _non_loopback_ipv4() -> str | None:
    """An IPv4 address of this machine other than 127.x, if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))  # TEST-NET address; nothing is sent for UDP connect
            address = probe.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") or address == "0.0.0.0" else address


def _tcp_accepts(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(1.0)
        return probe.connect_ex((host, port)) == 0


def test_shipped_files_are_loopback_only_without_scouting() -> None:
    service = describe_config(build_config("service"))
    assert service["mode"] == "peer"
    assert service["listen"] == ["tcp/127.0.0.1:7447"]
    assert service["multicast_scouting"] is False
    assert service["gossip"] is False
    max_message = build_config("service").get_json("transport/link/rx/max_message_size")
    assert json.loads(max_message) == 16 * 1024 * 1024
    client = describe_config(build_config("client"))
    assert client["listen"] == []
    assert client["connect"] == ["tcp/127.0.0.1:7447"]
    assert client["multicast_scouting"] is False
    assert client["gossip"] is False
    # Zenoh's own default would listen on every interface with scouting on: the files matter.
    assert describe_config(zenoh.Config())["multicast_scouting"] is True
    for path in DEFAULT_CONFIG_FILES.values():
        assert path.suffix == ".json5" and path.is_file()


def test_overrides_apply_in_order(tmp_path: Path) -> None:
    config = build_config(
        "service",
        listen=["tcp/127.0.0.1:7999"],
        connect=["tcp/127.0.0.1:7998"],
        overrides={"scouting/gossip/enabled": "true", "listen/endpoints": '["tcp/127.0.0.1:7997"]'},
    )
    summary = describe_config(config)
    assert summary["listen"] == ["tcp/127.0.0.1:7997"]
    assert summary["connect"] == ["tcp/127.0.0.1:7998"]
    assert summary["gossip"] is True
    custom = tmp_path / "mine.json5"
    custom.write_text(
        '// comment\n{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7996"] } }\n'
    )
    assert describe_config(build_config("service", config_file=custom))["listen"] == [
        "tcp/127.0.0.1:7996"
    ]
    assert parse_override("scouting/multicast/enabled:false") == (
        "scouting/multicast/enabled",
        "false",
    )


def test_bad_configuration_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ZenohConfigError, match="expected an existing json5 file"):
        build_config("service", config_file=tmp_path / "missing.json5")
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="expected valid Zenoh json5"):
        build_config("service", config_file=broken)
    with pytest.raises(ZenohConfigError, match="expected an endpoint"):
        build_config("service", listen=["127.0.0.1:7447"])
    with pytest.raises(ZenohConfigError, match="expected a list of endpoints"):
        build_config("client", connect="tcp/127.0.0.1:7447")
    with pytest.raises(ZenohConfigError, match="rejected by Zenoh"):
        build_config("service", overrides={"mode": '"emperor"'})
    with pytest.raises(ZenohConfigError, match="expected KEY:VALUE"):
        parse_override("scouting/gossip/enabled")
    with pytest.raises(ZenohConfigError, match="role"):
        build_config("router")


def test_default_session_listens_on_loopback_only(port: int) -> None:
    """The host comes from the shipped file (the test only moves its port off 7447, which
    another service may hold); what is checked is what the session bound and reports."""
    (shipped,) = describe_config(build_config("service"))["listen"]
    endpoint = re.sub(r":\d+$", f":{port}", shipped)
    assert endpoint != shipped and endpoint.endswith(f":{port}")
    with zenoh.open(build_config("service", listen=[endpoint])) as service:
        # The kernel's socket table: one listener on this port, bound to loopback only.
        deadline = time.monotonic() + 5.0
        while not listening_addresses(port) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert listening_addresses(port) == ["127.0.0.1"]
        # The session's own report of the link a client opened: its local end is the listener.
        with zenoh.open(build_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as client:
            while not service.info.links() and time.monotonic() < deadline + 5.0:
                time.sleep(0.02)
            assert [str(link.src) for link in service.info.links()] == [f"tcp/127.0.0.1:{port}"]
            assert [link.zid for link in service.info.links()] == [client.info.zid()]
        other = _non_loopback_ipv4()
        if other is not None:
            assert not _tcp_accepts(other, port), f"service port reachable on {other}"
    assert listening_addresses(port) == [] and not _tcp_accepts("127.0.0.1", port)


def test_client_session_opens_no_listener(port: int) -> None:
    service_config = build_config("service", listen=[f"tcp/127.0.0.1:{port}"])
    client_config = build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(service_config) as service, zenoh.open(client_config) as client:
        deadline = time.monotonic() + 5.0
        while not client.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert service.info.zid() in client.info.peers_zid()
        # A client has no locators of its own: every link it holds is one it dialled.
        links = client.info.links()
        assert links, "expected one link to the service"
        assert all(str(link.dst).endswith(f":{port}") for link in links)


def test_exposure_warnings_name_every_way_beyond_loopback(tmp_path: Path) -> None:
    from defgoal_sys.services.config import exposure_warnings

    shipped = describe_config(build_config("service"))
    assert exposure_warnings(shipped, shipped["listen"]) == []
    for endpoint in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.0.2.7:7447", "tls/[::]:0"):
        summary = describe_config(build_config("service", listen=[endpoint]))
        warnings = exposure_warnings(summary, summary["listen"])
        assert len(warnings) == 1 and warnings[0].startswith(f"listening on {endpoint}"), warnings
        assert "no authentication" in warnings[0]
    for endpoint in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447",
                     "unixsock-stream/tmp/defgoal.sock"):
        summary = describe_config(build_config("service", listen=[endpoint]))
        assert exposure_warnings(summary, summary["listen"]) == [], endpoint
    no_listen = tmp_path / "no_listen.json5"
    no_listen.write_text('{ mode: "peer", scouting: { multicast: { enabled: false }, '
                         'gossip: { enabled: false } } }')
    summary = describe_config(build_config("service", config_file=no_listen))
    assert summary["listen"] == ["tcp/[::]:0"] and summary["listen_configured"] is False
    (warning,) = exposure_warnings(summary, summary["listen"])
    assert "no listen endpoint configured: Zenoh's default" in warning
    scouting = describe_config(
        build_config("service", overrides={"scouting/multicast/enabled": "true"})
    )
    (warning,) = exposure_warnings(scouting, scouting["listen"])
    assert warning.startswith("multicast scouting is on")


def test_bound_endpoints_resolve_port_zero_to_the_real_port() -> None:
    from defgoal_sys.services.config import bound_endpoints

    with zenoh.open(build_config("service", listen=["tcp/127.0.0.1:0"])):
        (bound,) = bound_endpoints(["tcp/127.0.0.1:0"])
        port = int(bound.rsplit(":", 1)[1])
        assert bound == f"tcp/127.0.0.1:{port}" and port > 0
        assert _tcp_accepts("127.0.0.1", port)
    assert bound_endpoints(["tcp/127.0.0.1:7447"], sockets=[]) == ["tcp/127.0.0.1:7447"]
    pairs = [("[::]", 41000), ("0.0.0.0", 41001), ("127.0.0.1", 7447)]
    assert bound_endpoints(["tcp/[::]:0", "tcp/0.0.0.0:0", "tcp/127.0.0.1:7447"], pairs) == [
        "tcp/[::]:41000", "tcp/0.0.0.0:41001", "tcp/127.0.0.1:7447"
    ]


def test_tls_listener_without_key_is_refused_with_what_to_set(tmp_path: Path) -> None:
    from defgoal_sys.services.config import check_tls

    check_tls(build_config("service"))
    with pytest.raises(ZenohConfigError, match="listen_private_key.*listen_certificate"):
        check_tls(build_config("service", listen=["tls/127.0.0.1:7447"]))
    with pytest.raises(ZenohConfigError, match="expected an existing file"):
        check_tls(build_config("service", overrides={
            "transport/link/tls/root_ca_certificate": f'"{tmp_path / "nope.pem"}"'}))
