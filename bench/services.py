"""Benchmark of the Zenoh goal service: latency, overhead over the model, throughput.

Run: ``.venv/bin/python bench/services.py [--requests 40] [--points 2048]
[--duration 4] [--concurrency 1 4 16]``.

A real service process (``python -m defgoal_sys.services goal --task retraction
--allow-untrained --threads 1``, shipped checkpoint if present, else the untrained
network) listens on a free loopback port; this process is the client. Prints one JSON line
per measurement::

    {"bench": "services", "measure": "wire", ...}        encode/decode cost, in-process
    {"bench": "services", "measure": "model_inprocess", ...}  pipeline.predict here (baseline)
    {"bench": "services", "measure": "latency", ...}     sequential goal requests
    {"bench": "services", "measure": "rejected_round_trip", ...}  model-free path
    {"bench": "services", "measure": "throughput", "clients": C, ...}

``latency``: round trip ``rtt`` per request, the service's own model time ``model`` (from
the reply's ``model_time_ns``, measured around the model call in the service) and
``overhead = rtt - model`` (client encode + Zenoh both ways + server decode/validate +
reply encode + client decode/validate), as p50/p99 in milliseconds, plus
``rtt_p50_over_model_inprocess_p50`` against the in-process baseline of the same run.
``rejected_round_trip``: the same full-size request with its last float set to NaN, sent
to the same service; it is decoded and validated completely and answered with a JSON
error, so it times the service stack without the model (and without the wake-up after a
long model run that inflates ``overhead`` on a loaded machine).
``throughput``: C client threads (one GoalClient each, one shared session) calling
back to back for ``--duration`` s; completed requests per second and their p50 latency.
All traffic is on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.client import GoalClient
from defgoal_sys.services import wire
from defgoal_sys.services.config import build_config
from defgoal_sys.services.models import DEFAULT_CHECKPOINT_DIR, checkpoint_path, load_pipelines

REPO = Path(__file__).resolve().parents[1]
TASK = "retraction"


def _emit(**fields: object) -> None:
    print(json.dumps({"bench": "services", **fields}), flush=True)


def _percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    values = np.asarray(samples_s) * 1e3
    return {
        "p50_ms": round(float(np.percentile(values, 50)), 4),
        "p99_ms": round(float(np.percentile(values, 99)), 4),
    }


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _inputs(points: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    current = rng.uniform([-0.06, -0.04, 0.0], [0.06, 0.04, 0.004], size=(points, 3)).astype(
        np.float32
    )
    context = (rng.normal(size=(points, 3)) * [0.05, 0.03, 0.015]).astype(np.float32)
    return {"current_W": current, "context_W": context}


def _start_service(port: int) -> subprocess.Popen:
    command = [
        sys.executable,
        "-m",
        "defgoal_sys.services",
        "goal",
        "--task",
        TASK,
        "--allow-untrained",
        "--threads",
        "1",
        "--log-level",
        "WARNING",
        "--listen",
        f"tcp/127.0.0.1:{port}",
    ]
    process = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    ready, _, _ = select.select([process.stdout], [], [], 120.0)
    line = process.stdout.readline() if ready else ""
    if not line or json.loads(line).get("event") != "ready":
        process.kill()
        raise RuntimeError(f"service did not become ready (got {line!r})")
    return process


def measure_wire(arrays: dict[str, np.ndarray], repeats: int) -> None:
    """Encode/decode cost of one request and one reply, in this process."""
    goal = np.zeros((512, 3), np.float32)
    request = wire.encode_request("goal", arrays, "bench-1")
    reply = wire.encode_reply("goal", {"goal_W": goal}, "bench-1", 1)
    steps = {
        "encode_request": lambda: wire.encode_request("goal", arrays, "bench-1"),
        "decode_request": lambda: wire.decode_request("goal", request, wire.ENCODING),
        "encode_reply": lambda: wire.encode_reply("goal", {"goal_W": goal}, "bench-1", 1),
        "decode_reply": lambda: wire.decode_reply("goal", reply, wire.ENCODING),
    }
    for name, step in steps.items():
        samples = []
        for _ in range(repeats):
            started = time.perf_counter()
            step()
            samples.append(time.perf_counter() - started)
        _emit(
            measure="wire",
            step=name,
            request_bytes=len(request),
            reply_bytes=len(reply),
            **_percentiles_ms(samples),
        )


def measure_model_inprocess(arrays: dict[str, np.ndarray], repeats: int) -> float:
    """pipeline.predict in this process (same network as the service); returns p50 in s."""
    pipeline = load_pipelines(
        TASK, DEFAULT_CHECKPOINT_DIR, services=["goal"], allow_untrained=True
    )["goal"]
    pipeline.predict(arrays["current_W"], arrays["context_W"])
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        pipeline.predict(arrays["current_W"], arrays["context_W"])
        samples.append(time.perf_counter() - started)
    _emit(measure="model_inprocess", repeats=repeats, **_percentiles_ms(samples))
    return statistics.median(samples)


def measure_latency(
    client: GoalClient, arrays: dict[str, np.ndarray], requests: int, model_p50_s: float
) -> None:
    """Sequential requests: rtt, server-side model time and their difference."""
    for _ in range(3):
        client.request(arrays, timeout=30.0)
    rtts, models = [], []
    for _ in range(requests):
        started = time.perf_counter()
        reply = client.request(arrays, timeout=30.0)
        rtts.append(time.perf_counter() - started)
        models.append(reply.model_time_ns / 1e9)
    overheads = [rtt - model for rtt, model in zip(rtts, models, strict=True)]
    rtt, model, overhead = (
        _percentiles_ms(rtts),
        _percentiles_ms(models),
        _percentiles_ms(overheads),
    )
    _emit(
        measure="latency",
        requests=requests,
        rtt_p50_ms=rtt["p50_ms"],
        rtt_p99_ms=rtt["p99_ms"],
        model_p50_ms=model["p50_ms"],
        model_p99_ms=model["p99_ms"],
        overhead_p50_ms=overhead["p50_ms"],
        overhead_p99_ms=overhead["p99_ms"],
        overhead_target_p50_ms=0.5,
        rtt_p50_over_model_inprocess_p50=round(statistics.median(rtts) / model_p50_s, 4),
    )


def measure_rejected_round_trip(
    client: GoalClient, arrays: dict[str, np.ndarray], requests: int
) -> None:
    """Model-free round trips through the real service: a full-size request whose last
    float is NaN passes framing, metadata and shape checks and is rejected by the final
    finiteness check, so it costs everything but the model (and a small JSON reply)."""
    payload = bytearray(wire.encode_request("goal", arrays, "bench-nan"))
    payload[-4:] = np.array([np.nan], np.float32).tobytes()
    payload = bytes(payload)
    samples = []
    for index in range(requests + 5):
        started = time.perf_counter()
        replies = list(
            client.session.get(client.key, payload=payload, encoding=wire.ENCODING, timeout=30.0)
        )
        elapsed = time.perf_counter() - started
        body = json.loads(replies[0].err.payload.to_bytes())
        if body["error"] != "non_finite":
            raise RuntimeError(f"expected a non_finite rejection, got {body}")
        if index >= 5:
            samples.append(elapsed)
    _emit(
        measure="rejected_round_trip",
        requests=requests,
        request_bytes=len(payload),
        **_percentiles_ms(samples),
    )


def measure_throughput(
    session: object, arrays: dict[str, np.ndarray], clients: int, duration_s: float
) -> None:
    """``clients`` threads calling back to back for ``duration_s``.

    Throughput counts the requests completed inside the window (requests still in flight
    when it closes are awaited but not counted), divided by the window length.
    """
    completions: list[tuple[float, float]] = []  # (finish time, latency), seconds
    lock = threading.Lock()
    window_start = time.perf_counter()
    window_end = window_start + duration_s

    def run() -> None:
        client = GoalClient(session, TASK, timeout=60.0)
        while time.perf_counter() < window_end:
            started = time.perf_counter()
            client.request(arrays)
            finished = time.perf_counter()
            with lock:
                completions.append((finished, finished - started))

    threads = [threading.Thread(target=run) for _ in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    inside = [latency for finished, latency in completions if finished <= window_end]
    _emit(
        measure="throughput",
        clients=clients,
        window_s=duration_s,
        completed_in_window=len(inside),
        requests_per_s=round(len(inside) / duration_s, 3),
        latency_p50_ms=_percentiles_ms(inside)["p50_ms"] if inside else None,
        latency_p99_ms=_percentiles_ms(inside)["p99_ms"] if inside else None,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=40, help="sequential latency requests")
    parser.add_argument("--points", type=int, default=2048, help="points in each request cloud")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds per throughput level")
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16])
    args = parser.parse_args()
    torch.set_num_threads(1)
    arrays = _inputs(args.points)
    trained = checkpoint_path(TASK, "goal", DEFAULT_CHECKPOINT_DIR).is_file()
    _emit(
        measure="setup",
        task=TASK,
        points=args.points,
        model="shipped" if trained else "untrained",
        cpu_count=os.cpu_count(),
        transport="tcp/127.0.0.1 (separate service process)",
    )
    measure_wire(arrays, repeats=200)
    model_p50_s = measure_model_inprocess(arrays, repeats=max(5, args.requests // 4))
    port = _free_port()
    service = _start_service(port)
    try:
        config = build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
        with GoalClient(config, TASK, timeout=30.0) as client:
            client.wait_until_available(timeout=30.0)
            measure_latency(client, arrays, args.requests, model_p50_s)
            measure_rejected_round_trip(client, arrays, requests=200)
            for clients in args.concurrency:
                measure_throughput(client.session, arrays, clients, args.duration)
    finally:
        service.send_signal(signal.SIGTERM)
        service.wait(timeout=30)


if __name__ == "__main__":
    main()
