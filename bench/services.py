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
import collections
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

# Run as a script: import this checkout's package, not whichever one the venv installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from defgoal_sys.nets.pipelines import DEFAULT_CHECKPOINT_DIR, checkpoint_path, load_pipelines  # noqa: E402
from defgoal_sys.services import wire  # noqa: E402
from defgoal_sys.services.client import ClientError, GoalClient, ServiceError  # noqa: E402
from defgoal_sys.services.config import build_config  # noqa: E402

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


def _start_service(port: int, extra: list[str] | None = None) -> subprocess.Popen:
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
        *(extra or []),
    ]
    process = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    ready, _, _ = select.select([process.stdout], [], [], 300.0)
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


def _stop_service(service: subprocess.Popen) -> None:
    service.send_signal(signal.SIGTERM)
    try:
        service.wait(timeout=30)
    except subprocess.TimeoutExpired:
        service.kill()
        service.wait(timeout=30)


def _rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (Linux ``/proc``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


SHM_KEY = "transport/shared_memory/enabled"


def measure_shm(points_list: list[int], requests: int) -> None:
    """Same-run latency of the goal service with Zenoh shared memory on and off.

    Two service processes (one per setting) and one client session per setting (the client
    must have it on too for the transport to use it); requests alternate between the two
    settings so that machine load affects both alike. One line per cloud size with both
    p50s and ``p50_ratio_shm_on_over_off`` (< 1: shared memory helps).
    """
    services, clients = {}, {}
    try:
        for enabled in (True, False):
            port = _free_port()
            value = "true" if enabled else "false"
            services[enabled] = _start_service(port, ["--cfg", f"{SHM_KEY}:{value}"])
            config = build_config(
                "client", connect=[f"tcp/127.0.0.1:{port}"], overrides={SHM_KEY: value}
            )
            clients[enabled] = GoalClient(config, TASK, timeout=30.0)
            clients[enabled].wait_until_available(timeout=30.0)
        for points in points_list:
            arrays = _inputs(points)
            samples: dict[bool, list[float]] = {True: [], False: []}
            rtts: dict[bool, list[float]] = {True: [], False: []}
            for index in range(requests + 3):
                for enabled in (True, False) if index % 2 else (False, True):
                    started = time.perf_counter()
                    reply = clients[enabled].request(arrays)
                    rtt = time.perf_counter() - started
                    if index >= 3:
                        samples[enabled].append(rtt - reply.model_time_ns / 1e9)
                        rtts[enabled].append(rtt)
            on, off = statistics.median(samples[True]), statistics.median(samples[False])
            rtt_on, rtt_off = statistics.median(rtts[True]), statistics.median(rtts[False])
            _emit(
                measure="shared_memory",
                points=points,
                request_bytes=len(wire.encode_request("goal", arrays)),
                requests=requests,
                overhead_p50_ms_shm_on=round(on * 1e3, 4),
                overhead_p50_ms_shm_off=round(off * 1e3, 4),
                p50_ratio_shm_on_over_off=round(on / off, 4),
                rtt_p50_ms_shm_on=round(rtt_on * 1e3, 4),
                rtt_p50_ms_shm_off=round(rtt_off * 1e3, 4),
                rtt_p50_ratio_shm_on_over_off=round(rtt_on / rtt_off, 4),
                note="overhead = round trip minus the service's model time",
            )
    finally:
        for client in clients.values():
            client.close()
        for service in services.values():
            _stop_service(service)


# One client session in a process of its own: open, three goal requests, close. A separate
# process per session is what an independent client is; sessions opened one after another
# in one process share that process's Zenoh shared-memory pool and hide its cost.
SESSION_SCRIPT = """
import sys
import numpy as np
from defgoal_sys.services.client import GoalClient
from defgoal_sys.services.config import build_config
config = build_config("client", connect=[sys.argv[1]], overrides={
    "open/return_conditions/declares": "false",
    "transport/shared_memory/enabled": "true",  # a client with Zenoh's default
})
points = int(sys.argv[2])
rng = np.random.default_rng(0)
cloud = rng.uniform(-0.05, 0.05, size=(points, 3)).astype(np.float32)
with GoalClient(config, "retraction", timeout=60.0) as client:
    client.wait_until_available(timeout=60.0)
    for _ in range(3):
        client.predict(cloud, cloud)
"""


def session_churn(port: int, sessions: int, points: int, parallel: int = 4) -> None:
    """``sessions`` client sessions, each in its own process (``parallel`` at a time), that
    open, send three goal requests of ``points`` points and close."""
    endpoint = f"tcp/127.0.0.1:{port}"
    started = 0
    running: list[subprocess.Popen] = []
    while started < sessions or running:
        while started < sessions and len(running) < parallel:
            running.append(
                subprocess.Popen(
                    [sys.executable, "-c", SESSION_SCRIPT, endpoint, str(points)], cwd=REPO
                )
            )
            started += 1
        process = running.pop(0)
        if process.wait(timeout=300) != 0:
            raise RuntimeError(f"client session process exited with {process.returncode}")


def measure_session_memory(sessions: int, points: int, extra: list[str] | None = None) -> dict:
    """Service RSS growth over ``sessions`` client sessions that open, query and close.

    Warms up with 4 sessions, then runs ``sessions`` more in two halves and reports the
    growth per session over all of them and over the second half alone (flat when that
    stays near zero).
    """
    port = _free_port()
    service = _start_service(port, extra)
    try:
        session_churn(port, 4, points)
        time.sleep(0.5)
        before = _rss_bytes(service.pid)
        session_churn(port, sessions // 2, points)
        time.sleep(0.5)
        middle = _rss_bytes(service.pid)
        session_churn(port, sessions - sessions // 2, points)
        time.sleep(0.5)
        after = _rss_bytes(service.pid)
    finally:
        _stop_service(service)
    result = {
        "measure": "session_memory",
        "sessions": sessions,
        "points": points,
        "service_args": extra or [],
        "client_shared_memory": True,
        "rss_before_mb": round(before / 1e6, 2),
        "rss_middle_mb": round(middle / 1e6, 2),
        "rss_after_mb": round(after / 1e6, 2),
        "growth_mb_per_session": round((after - before) / sessions / 1e6, 4),
        "growth_mb_per_session_second_half": round(
            (after - middle) / (sessions - sessions // 2) / 1e6, 4
        ),
        "target_mb_per_session": 2.0,
    }
    _emit(**result)
    return result


def _stopped_stats(service: subprocess.Popen) -> dict:
    """SIGTERM, then the service's ``stopped`` line: its per-service counters."""
    service.send_signal(signal.SIGTERM)
    try:
        for line in service.stdout:
            if line.startswith("{") and json.loads(line).get("event") == "stopped":
                return json.loads(line)["stats"]
    finally:
        service.wait(timeout=30)
    raise RuntimeError("the service printed no stopped line")


def measure_clients(clients: int, points: int, timeout_s: float, duration_s: float) -> dict:
    """``clients`` clients (one session each) calling back to back with ``timeout_s``
    timeouts for ``duration_s``: how many answers the service computed and how many of
    them a client received in time (``delivered_over_computed``, target >= 0.9)."""
    arrays = _inputs(points)
    port = _free_port()
    service = _start_service(port)
    outcomes: collections.Counter = collections.Counter()
    lock = threading.Lock()
    end = time.perf_counter() + duration_s

    def run(client: GoalClient) -> None:
        while time.perf_counter() < end:
            try:
                client.request(arrays, timeout=timeout_s)
                outcome = "ok"
            except ServiceError as error:
                outcome = error.code
            except ClientError as error:
                outcome = type(error).__name__
            with lock:
                outcomes[outcome] += 1

    sessions = [
        GoalClient(build_config("client", connect=[f"tcp/127.0.0.1:{port}"]), TASK, timeout=timeout_s)
        for _ in range(clients)
    ]
    try:
        for client in sessions:
            client.wait_until_available(timeout=60.0)
        threads = [threading.Thread(target=run, args=(client,)) for client in sessions]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    finally:
        for client in sessions:
            client.close()
        stats = _stopped_stats(service)["goal"]
    result = {
        "measure": "clients",
        "clients": clients,
        "points": points,
        "timeout_s": timeout_s,
        "window_s": duration_s,
        "computed": stats["ok"],
        "delivered": outcomes["ok"],
        "delivered_over_computed": round(outcomes["ok"] / max(1, stats["ok"]), 4),
        "client_outcomes": dict(outcomes),
        "service_errors": stats["errors"],
        "target_delivered_over_computed": 0.9,
    }
    _emit(**result)
    return result


def measure_flood(points: int, flood_points: int, flood_requests: int, requests: int) -> dict:
    """A lone goal client's latency alone, then while another client (own session) keeps
    ``flood_requests`` requests of ``flood_points`` points queued; target: the p50 during
    the flood at most 3x the idle p50."""
    arrays, flood_arrays = _inputs(points), _inputs(flood_points)
    port = _free_port()
    service = _start_service(port)
    endpoint = f"tcp/127.0.0.1:{port}"
    stop = threading.Event()
    flood_done = collections.Counter()

    def flood(client: GoalClient) -> None:
        payload = wire.encode_request(
            "goal", flood_arrays, client_id=client.client_id, timeout_ms=60_000
        )
        while not stop.is_set():
            handlers = [
                client.session.get(client.key, payload=payload, encoding=wire.ENCODING, timeout=60.0)
                for _ in range(flood_requests)
            ]
            for handler in handlers:
                for reply in handler:
                    flood_done["ok" if reply.ok is not None else "error"] += 1

    def timed(client: GoalClient) -> list[float]:
        samples = []
        for _ in range(requests):
            started = time.perf_counter()
            client.request(arrays, timeout=30.0)
            samples.append(time.perf_counter() - started)
        return samples

    try:
        with GoalClient(build_config("client", connect=[endpoint]), TASK) as lone, GoalClient(
            build_config("client", connect=[endpoint]), TASK
        ) as flooder:
            lone.wait_until_available(timeout=60.0)
            flooder.wait_until_available(timeout=60.0)
            timed(lone)  # warm-up
            idle = timed(lone)
            thread = threading.Thread(target=flood, args=(flooder,))
            thread.start()
            time.sleep(0.5)
            during = timed(lone)
            stop.set()
            thread.join()
    finally:
        stats = _stopped_stats(service)["goal"]
    idle_p50, during_p50 = statistics.median(idle), statistics.median(during)
    result = {
        "measure": "flood",
        "points": points,
        "flood_points": flood_points,
        "flood_requests_in_flight": flood_requests,
        "requests": requests,
        "lone_idle_p50_ms": round(idle_p50 * 1e3, 3),
        "lone_during_flood_p50_ms": round(during_p50 * 1e3, 3),
        "during_over_idle_p50": round(during_p50 / idle_p50, 3),
        "flood_replies": dict(flood_done),
        "service": stats,
        "target_during_over_idle_p50": 3.0,
    }
    _emit(**result)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=40, help="sequential latency requests")
    parser.add_argument("--points", type=int, default=2048, help="points in each request cloud")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds per throughput level")
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument(
        "--mode",
        choices=["standard", "shm", "memory", "clients", "flood"],
        default="standard",
        help="standard: wire/latency/throughput; shm: shared memory on vs off in one run; "
        "memory: service RSS over --sessions client sessions; clients: --clients clients "
        "with --timeout; flood: a lone client's latency during another client's flood",
    )
    parser.add_argument("--clients", type=int, default=16, help="clients (clients mode)")
    parser.add_argument("--timeout", type=float, default=1.0, help="client timeout, s (clients)")
    parser.add_argument("--flood-points", type=int, default=50_000, help="points (flood)")
    parser.add_argument("--flood-requests", type=int, default=30, help="in flight (flood)")
    parser.add_argument("--sessions", type=int, default=100, help="client sessions (memory)")
    parser.add_argument(
        "--memory-compare-shm",
        action="store_true",
        help="memory: also measure a service with shared memory forced on",
    )
    parser.add_argument(
        "--shm-points", type=int, nargs="+", default=[2048, 50_000], help="cloud sizes (shm)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.mode == "shm":
        measure_shm(args.shm_points, args.requests)
        return
    if args.mode == "clients":
        measure_clients(args.clients, args.points, args.timeout, args.duration)
        return
    if args.mode == "flood":
        measure_flood(args.points, args.flood_points, args.flood_requests, args.requests)
        return
    if args.mode == "memory":
        measure_session_memory(args.sessions, args.points)
        if args.memory_compare_shm:
            measure_session_memory(args.sessions, args.points, ["--cfg", f"{SHM_KEY}:true"])
        return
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
