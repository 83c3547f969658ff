"""The service's memory stays bounded while client sessions come and go: each client is a
process of its own (as independent clients are) with Zenoh shared memory on, and the
shipped service configuration keeps it off, so no client's shared-memory pool is mapped
into the service for good. Uses the benchmark's own measurement (bench/services.py
``--mode memory``) with fewer sessions."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

from defgoal_sys.services.config import build_config

BENCH = Path(__file__).resolve().parents[2] / "bench" / "services.py"
_LOG = logging.getLogger(__name__)


def _bench_module() -> object:
    spec = importlib.util.spec_from_file_location("bench_services", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shipped_configs_turn_shared_memory_off() -> None:
    for role in ("service", "client"):
        assert json.loads(build_config(role).get_json("transport/shared_memory/enabled")) is False


def test_service_rss_is_bounded_over_20_client_sessions() -> None:
    result = _bench_module().measure_session_memory(sessions=20, points=50_000)
    _LOG.info("service memory over 20 client sessions: %s", result)
    assert result["growth_mb_per_session"] <= 2.0, result
    assert result["growth_mb_per_session_second_half"] <= 2.0, result
