"""Mutual TLS with the shipped TLS configurations (services/zenoh_*_tls.json5): test
certificates are made here with the openssl binary, in tmp_path, by the steps that
services/README.md gives. A client with a certificate from the service's CA is served; a
client without a certificate, one with a certificate from another CA, and a plain-TCP
client get nothing."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from defgoal_sys.services.client import GoalClient, ServiceUnavailableError
from defgoal_sys.services.config import SERVICES_DIR, build_config, check_tls, describe_config
from defgoal_sys.services.server import ServiceServer

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
TASK = "retraction"
TLS = "transport/link/tls"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(folder: Path, name: str) -> None:
    """``<name>.key``/``<name>.pem``: a self-signed CA (README step 1)."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-subj", f"/CN=defgoal {name}",
             cwd=folder)


def make_leaf(folder: Path, ca: str, name: str) -> None:
    """``<name>.key``/``<name>.pem`` signed by ``ca``, for localhost / 127.0.0.1 (README
    steps 2 and 3)."""
    (folder / f"{name}.ext").write_text(
        "basicConstraints=CA:FALSE\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key",
             "-out", f"{name}.csr", "-subj", f"/CN=defgoal {name}", cwd=folder)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-days", "2", "-out", f"{name}.pem", "-extfile", f"{name}.ext",
             cwd=folder)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    make_ca(folder, "ca")
    make_leaf(folder, "ca", "service")
    make_leaf(folder, "ca", "client")
    make_ca(folder, "other_ca")
    make_leaf(folder, "other_ca", "intruder")
    return folder


def _paths(**files: Path | None) -> dict[str, str]:
    return {f"{TLS}/{key}": "null" if path is None else f'"{path}"' for key, path in files.items()}


class _GoalModel:
    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        return np.full((512, 3), 0.01, np.float32)


def _client(port: int, certs: Path, key: str | None, ca: str = "ca") -> GoalClient:
    overrides = _paths(
        root_ca_certificate=certs / f"{ca}.pem",
        connect_private_key=None if key is None else certs / f"{key}.key",
        connect_certificate=None if key is None else certs / f"{key}.pem",
    )
    config = build_config(
        "client",
        config_file=SERVICES_DIR / "zenoh_client_tls.json5",
        connect=[f"tls/localhost:{port}"],
        overrides={**overrides, "open/return_conditions/declares": "false"},
    )
    return GoalClient(config, TASK, timeout=2.0)


def test_mutual_tls_serves_only_clients_with_a_certificate_from_its_ca(
    certs: Path, port: int
) -> None:
    config = build_config(
        "service",
        config_file=SERVICES_DIR / "zenoh_service_tls.json5",
        listen=[f"tls/127.0.0.1:{port}"],
        overrides=_paths(
            root_ca_certificate=certs / "ca.pem",
            listen_private_key=certs / "service.key",
            listen_certificate=certs / "service.pem",
        ),
    )
    check_tls(config)
    assert describe_config(config)["mtls"] is True
    cloud = np.zeros((8, 3), np.float32)
    with zenoh.open(config) as session, ServiceServer(session, TASK, {"goal": _GoalModel()}):
        with _client(port, certs, "client") as trusted:
            trusted.wait_until_available(timeout=20.0)
            assert np.array_equal(trusted.predict(cloud, cloud), np.full((512, 3), 0.01, np.float32))
        for key, ca in ((None, "ca"), ("intruder", "other_ca"), ("intruder", "ca")):
            with _client(port, certs, key, ca) as untrusted:
                assert not untrusted.is_available(timeout=1.5), (key, ca)
                with pytest.raises(ServiceUnavailableError):
                    untrusted.predict(cloud, cloud)
        plain = build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
        with GoalClient(plain, TASK, timeout=2.0) as tcp_client:
            assert not tcp_client.is_available(timeout=1.5)
            with pytest.raises(ServiceUnavailableError):
                tcp_client.predict(cloud, cloud)


def test_shipped_tls_files_need_their_certificates() -> None:
    service = build_config("service", config_file=SERVICES_DIR / "zenoh_service_tls.json5")
    summary = describe_config(service)
    assert summary["listen"] == ["tls/127.0.0.1:7447"] and summary["mtls"] is True
    assert summary["multicast_scouting"] is False and summary["gossip"] is False
    if not (SERVICES_DIR / "certs" / "service.key").is_file():
        with pytest.raises(ValueError, match="expected an existing file"):
            check_tls(service)
