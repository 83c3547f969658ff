"""MeshCat inspection: loopback binding, overlays, the offline recording, the live page.

Real Drake, a real Meshcat server on 127.0.0.1, a real retraction episode on a coarse mesh,
and Debian's chromium rendering the live page and the recorded HTML headless.
"""

import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
from matplotlib.image import imread
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

from defgoal_sys.diagram import GOAL_SOURCE_NAME, AddScriptedDemonstrator, MakeTaskDiagram, hold_plan
from defgoal_sys.episode import episode_workdir, make_demonstration_diagram, run_episode, scripted_status_fn
from defgoal_sys.scenario import load_scenario
from defgoal_sys.station import InitializeStation
from defgoal_sys.systems.meshcat_overlay import MeshcatOverlay, OverlayInputError, OverlayStyle
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params
from defgoal_sys.tasks.scenes import plan_demonstration
from defgoal_sys.visualization import (
    DRAKE_DEFORMABLES_PATH,
    TARGET_PLANE_PATH,
    RecordingOptions,
    VisualizationError,
    embedded_commands,
    external_resource_urls,
    listening_addresses,
    make_meshcat,
    start_episode_recording,
)

REPO = Path(__file__).resolve().parents[1]
COARSE = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6}
COARSE_CLI = ["--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed "
                                    "(bash scripts/setup.sh --test installs Debian's chromium)")


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(None, task="retraction", overrides=COARSE)


@pytest.fixture(scope="module")
def meshcat():
    return make_meshcat(0)


def screenshot(url: str, path: Path, *, budget_ms: int, size: tuple[int, int] = (800, 600)) -> np.ndarray:
    """Renders ``url`` in headless chromium at ``size`` (width, height) pixels; returns the
    (H, W, 3) image in [0, 1]."""
    with tempfile.TemporaryDirectory(prefix="chromium_profile_") as profile:
        command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                   "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                   f"--user-data-dir={profile}", f"--screenshot={path}", f"--window-size={size[0]},{size[1]}",
                   f"--virtual-time-budget={budget_ms}", url]
        completed = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert completed.returncode == 0 and path.is_file(), completed.stderr[-2000:]
    return imread(path)[:, :, :3]


def green_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of the goal cloud's green (high G, R and B well below)."""
    red, green, blue = image[..., 0], image[..., 1], image[..., 2]
    return (green > 0.5) & (green - red > 0.3) & (green - blue > 0.3)


def tissue_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of the tissue's lit tan surface (drawn by Drake's MeshcatVisualizer)."""
    red, green, blue = image[..., 0], image[..., 1], image[..., 2]
    return (red > 0.75) & (green > 0.6) & (blue < 0.65) & (red - blue > 0.2) & (green - blue > 0.15)


def visible_at(keys: list[tuple[float, bool]], frame: float) -> bool:
    """Value of a discrete (boolean) track at ``frame``: the last key at or before it."""
    earlier = [value for time, value in keys if time <= frame + 1e-9]
    return earlier[-1] if earlier else keys[0][1]


def command_for(commands: list[bytes], kind: bytes, path: str) -> list[bytes]:
    """Embedded commands of type ``kind`` whose path is exactly ``path``."""
    encoded = path.encode()
    header = bytes([0xA0 | len(encoded)]) + encoded if len(encoded) < 32 else bytes([0xD9, len(encoded)]) + encoded
    return [command for command in commands if kind in command[:24] and header in command]


# --------------------------------------------------------------------------------------
# The server binds loopback only.


def test_meshcat_listens_on_loopback_only(meshcat):
    port = meshcat.port()
    assert meshcat.web_url() == f"http://127.0.0.1:{port}"
    assert listening_addresses(port) == ["127.0.0.1"]
    if shutil.which("ss"):  # the same socket table, as iproute2 prints it
        listed = subprocess.run(["ss", "-ltnH", f"sport = :{port}"], capture_output=True, text=True).stdout
        assert listed.split()[3] == f"127.0.0.1:{port}", listed
    with urllib.request.urlopen(meshcat.web_url(), timeout=10) as response:
        assert response.status == 200 and b"meshcat" in response.read().lower()
    # 127.0.0.2 is this machine too: a server on all interfaces answers there (the
    # control below), one bound to 127.0.0.1 does not.
    with socket.create_server(("0.0.0.0", 0)) as wide:
        wide_port = wide.getsockname()[1]
        assert listening_addresses(wide_port) == ["0.0.0.0"]
        socket.create_connection(("127.0.0.2", wide_port), timeout=5).close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.2", port), timeout=5)


def test_make_meshcat_skips_taken_ports_and_rejects_bad_ones(meshcat):
    taken = meshcat.port()
    other = make_meshcat(taken, max_tries=20)
    assert taken < other.port() < taken + 20 and listening_addresses(other.port()) == ["127.0.0.1"]
    with pytest.raises(VisualizationError, match=r"port expected None, 0 or 1024..65535, got 80"):
        make_meshcat(80)
    with pytest.raises(VisualizationError, match=r"max_tries expected an int >= 1, got 0"):
        make_meshcat(7000, max_tries=0)


# --------------------------------------------------------------------------------------
# The overlay system.


def _overlay_diagram(meshcat, object_cloud, context_cloud, goal_cloud, p_grasp, style=None):
    builder = DiagramBuilder()
    overlay = builder.AddSystem(MeshcatOverlay(meshcat, with_goal=True, style=style))
    for name, cloud in (("object_cloud_W", object_cloud), ("context_cloud_W", context_cloud),
                        ("goal_cloud_W", goal_cloud)):
        source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(cloud)))
        builder.Connect(source.get_output_port(), overlay.GetInputPort(name))
    point = builder.AddSystem(ConstantVectorSource(np.asarray(p_grasp, float)))
    builder.Connect(point.get_output_port(), overlay.GetInputPort("p_grasp_W"))
    return builder.Build(), overlay


def test_overlay_publishes_clouds_and_manipulation_point(meshcat):
    generator = np.random.default_rng(3)
    clouds = {name: generator.uniform(-0.05, 0.05, (count, 3)).astype(np.float32)
              for name, count in (("object_cloud", 300), ("context_cloud", 200), ("goal_cloud", 100))}
    p_grasp = np.array([0.01, -0.02, 0.03])
    style = OverlayStyle(prefix="/overlay_unit")
    diagram, _ = _overlay_diagram(meshcat, clouds["object_cloud"], clouds["context_cloud"],
                                  clouds["goal_cloud"], p_grasp, style)
    Simulator(diagram).Initialize()  # the initialization publish draws
    commands = embedded_commands(meshcat.StaticHtml())
    for name, cloud in clouds.items():
        sent = command_for(commands, b"set_object", style.path(name))
        assert len(sent) == 1 and cloud.astype("<f4").tobytes() in sent[0], name
    # The goal cloud is drawn green (three.js colour 0xRRGGBB); the sphere sits at the point.
    red, green, blue = (int(255 * channel) for channel in style.goal_rgba[:3])
    assert green > 200 and max(red, blue) < 60
    goal = command_for(commands, b"set_object", style.path("goal_cloud"))[0]
    assert b"\xa5color\xce" + struct.pack(">I", (red << 16) | (green << 8) | blue) in goal
    translation = b"".join(b"\xcb" + struct.pack(">d", value) for value in p_grasp)
    assert any(translation in command for command in command_for(
        commands, b"set_transform", style.path("manipulation_point/0")))


@pytest.mark.parametrize("bad, message", [
    (np.zeros((5, 2), np.float32), r"object_cloud_W: expected an \(N, 3\) cloud, got shape \(5, 2\)"),
    (np.array([[0.0, np.nan, 0.0]], np.float32), r"object_cloud_W: expected finite coordinates, got 1 non-finite"),
])
def test_overlay_rejects_malformed_clouds(meshcat, bad, message):
    good = np.zeros((4, 3), np.float32)
    diagram, _ = _overlay_diagram(meshcat, bad, good, good, np.zeros(3), OverlayStyle(prefix="/overlay_bad"))
    with pytest.raises(OverlayInputError, match=message):
        Simulator(diagram).Initialize()


def test_style_and_options_validate_themselves():
    with pytest.raises(OverlayInputError, match=r"goal_rgba: expected 4 values \(r, g, b, a\) in \[0, 1\]"):
        OverlayStyle(goal_rgba=(0.0, 1.0, 0.0))
    with pytest.raises(OverlayInputError, match=r"publish_period_s: expected a finite number > 0, got 0"):
        OverlayStyle(publish_period_s=0)
    with pytest.raises(OverlayInputError, match=r"prefix: expected an absolute path"):
        OverlayStyle(prefix="overlay")
    with pytest.raises(VisualizationError, match=r"frame_period_s \(0.01\) to span at least one animation frame"):
        RecordingOptions(frames_per_second=30.0, frame_period_s=0.01)


def test_external_resource_urls_finds_network_loads():
    page = ('<html><head><script src="https://cdn.example.org/x.js"></script>'
            '<link rel="stylesheet" href="//fonts.example.org/a.css"><script src="local.js"></script>'
            '<style>body { background: url(http://img.example.org/b.png) }</style></head>'
            '<body><img src="data:image/png;base64,AAAA"><script>fetch("data:application/octet-binary;base64,AA");'
            'fetch("https://api.example.org/q")</script></body></html>')
    found = external_resource_urls(page)
    assert "https://cdn.example.org/x.js" in found and "//fonts.example.org/a.css" in found
    assert any("img.example.org" in url for url in found) and any("api.example.org" in url for url in found)
    assert len(found) == 4
    assert external_resource_urls('<script src="meshcat.js"></script><img src="data:,x">') == []


# --------------------------------------------------------------------------------------
# The offline recording (tissue deformation included).


@pytest.fixture(scope="module")
def recorded_episode(scenario, tmp_path_factory):
    """A scripted coarse episode recorded on a fresh Meshcat; returns what the tests need."""
    meshcat = make_meshcat(0)
    empty_page_bytes = len(meshcat.StaticHtml().encode())
    recording = start_episode_recording(meshcat, RecordingOptions(frames_per_second=30.0, frame_period_s=0.1))
    params = sample_retraction_params(scenario, 0)
    with episode_workdir() as workdir:
        task = make_demonstration_diagram(scenario, params, mesh_dir=workdir, meshcat=meshcat)
        demo = scenario.demonstrator
        result, artifacts = run_episode(
            task, seed=0, policy_name="scripted", max_steps=task.policy.num_waypoints + 2,
            control_period_s=demo.control_period_s, settle_time_s=demo.settle_time_s,
            status_fn=scripted_status_fn(task))
    summary = recording.finish(tmp_path_factory.mktemp("recording") / "episode.html")
    return {"meshcat": meshcat, "task": task, "result": result, "artifacts": artifacts, "summary": summary,
            "recorder": task.diagram.GetSubsystemByName("tissue_recorder"), "empty_page_bytes": empty_page_bytes}


def test_recording_html_is_self_contained_with_one_tissue_frame_per_step(recorded_episode):
    summary, result = recorded_episode["summary"], recorded_episode["result"]
    recorder = recorded_episode["recorder"]
    assert not result.diverged and result.reason == "success"
    page = summary.path.read_text()
    assert summary.path.is_file() and summary.size_bytes == summary.path.stat().st_size
    assert external_resource_urls(page) == []
    assert re.findall(r"<script[^>]*\bsrc=", page) == [] and re.findall(r"<link[^>]*\bhref=", page) == []
    # One tissue frame per recorded step: t = 0, 0.1, ... up to the episode's end.
    expected = int(np.floor(result.sim_time_s / 0.1 + 1e-6)) + 1
    assert summary.frames["tissue"] in (expected - 1, expected) and summary.frames["tissue"] >= 20
    commands = embedded_commands(page)
    frame_objects = {match.group(1) for command in commands if b"set_object" in command[:24]
                     for match in [re.search(rb"/recording/tissue/frame_(\d+)", command)] if match}
    assert frame_objects == {str(k).encode() for k in range(summary.frames["tissue"])}
    assert len(recorder.frames_W) == summary.frames["tissue"]
    # Size: Meshcat's page itself plus a few kB per recorded step of this coarse mesh.
    per_frame = (summary.size_bytes - recorded_episode["empty_page_bytes"]) / summary.frames["tissue"]
    assert per_frame < 25_000 and summary.size_bytes < 4_000_000, (summary.size_bytes, per_frame)


def test_recording_carries_the_tissue_deformation(recorded_episode):
    summary, recorder = recorded_episode["summary"], recorded_episode["recorder"]
    task, artifacts = recorded_episode["task"], recorded_episode["artifacts"]
    commands = embedded_commands(summary.path.read_text())
    frames = recorder.frames_W
    surface = recorder.surface_vertex_indices
    # Frame 0 is the rest shape, the last one the retracted shape (0.05 s before the end).
    np.testing.assert_allclose(frames[0], task.station.tissue.reference_vertices_W[surface], atol=1e-6)
    assert np.abs(frames[-1] - artifacts.final_vertices_W[surface]).max() < 0.005
    lift = np.linalg.norm(frames[-1] - frames[0], axis=1).max()
    assert lift > 0.05, f"the free edge should have moved > 5 cm, moved {lift * 100:.1f} cm"
    # The page holds exactly these vertices, frame by frame.
    for index in (0, len(frames) // 2, len(frames) - 1):
        sent = command_for(commands, b"set_object", f"/recording/tissue/frame_{index}")
        assert len(sent) == 1 and frames[index].astype("<f4").tobytes() in sent[0], index
    # The animation shows exactly frame k during its slot and hides Drake's (final-shape) tissue.
    animations = [msgpack.unpackb(command) for command in commands if b"set_animation" in command[:24]]
    assert len(animations) == 1
    # It plays by itself, once, and holds its last frame.
    assert animations[0]["options"]["play"] is True and animations[0]["options"]["clampWhenFinished"] is True
    visible = {}
    for entry in animations[0]["animations"]:
        tracks = [track for track in entry["clip"]["tracks"] if track["name"] == ".visible"]
        if tracks:
            visible[entry["path"]] = sorted((key["time"], key["value"]) for key in tracks[0]["keys"])
    assert visible_at(visible[DRAKE_DEFORMABLES_PATH], 0) is False
    assert visible_at(visible["/recording"], 0) is True
    # Key times are animation frames; tissue frame k owns frames [3k, 3k + 3) at 30 fps.
    frames_per_slot = 0.1 * animations[0]["animations"][0]["clip"]["fps"]
    for index in range(len(frames)):
        middle = (index + 0.5) * frames_per_slot
        shown = [k for k in range(len(frames)) if visible_at(visible[f"/recording/tissue/frame_{k}"], middle)]
        assert shown == [index], (index, shown)


@needs_chromium
def test_recording_replays_offline_in_chromium(recorded_episode, tmp_path):
    """The page opened at the replay's start (``#t=0``) and end (``#t=end``, the seek script
    driving the embedded animation) draws the scene, and the tissue moved between them."""
    url = recorded_episode["summary"].path.as_uri()
    start = screenshot(url + "#t=0", tmp_path / "start.png", budget_ms=600, size=(480, 360))
    end = screenshot(url + "#t=end", tmp_path / "end.png", budget_ms=600, size=(480, 360))
    for image in (start, end):
        assert image.std() > 0.05 and len(np.unique((image * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200
        assert tissue_mask(image).mean() > 0.005, "the tissue should be drawn"
    changed = np.abs(start - end).max(axis=2) > 0.15
    assert changed.mean() > 0.02, f"replay start and end should differ, {changed.mean():.2%} of pixels do"


# --------------------------------------------------------------------------------------
# The live page in headless chromium.


def _fixed_goal_policy(goal_W: np.ndarray):
    """An ``add_policy``: a fixed goal cloud (drawn green) plus a demonstrator that holds still."""

    def build(builder, station):
        builder.AddNamedSystem(GOAL_SOURCE_NAME, ConstantValueSource(AbstractValue.Make(goal_W)))
        return AddScriptedDemonstrator(builder, station, hold_plan(station), control_period_s=0.05)

    return build


@needs_chromium
def test_live_page_shows_scene_and_green_goal(scenario, tmp_path):
    meshcat = make_meshcat(0)
    params = sample_retraction_params(scenario, 0)
    generator = np.random.default_rng(0)
    # A goal: the tissue's footprint 3 cm up (fixed, so no trained weights are involved).
    vertices = make_retraction_layout(scenario, params).tissue_mesh_W.vertices
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    goal_W = generator.uniform(low, high, (600, 3)).astype(np.float32)
    goal_W[:, 2] = high[2] + 0.03
    with episode_workdir() as workdir:
        layout = make_retraction_layout(scenario, params)
        grasp_W = plan_demonstration(scenario, layout).grasp_points_W
        task = MakeTaskDiagram(scenario, layout, mesh_dir=workdir, grasp_points_W=grasp_W,
                               add_policy=_fixed_goal_policy(goal_W), meshcat=meshcat)
        simulator = Simulator(task.diagram)
        InitializeStation(task.station, simulator.get_mutable_context())  # the PSM at its grasp pose
        simulator.Initialize()  # the initialization publish draws everything
    overlay = task.diagram.GetSubsystemByName("meshcat_overlay")
    assert overlay.num_input_ports() == 4  # object, context, goal, p_grasp
    assert meshcat.HasPath(overlay.style.path("goal_cloud")) and meshcat.HasPath(TARGET_PLANE_PATH)

    shown = screenshot(meshcat.web_url(), tmp_path / "live.png", budget_ms=4000)
    assert shown.std() > 0.05, "blank screenshot"
    assert tissue_mask(shown).sum() > 3000, "the tissue should fill a good part of the view"
    green = green_mask(shown)
    assert green.sum() > 800, f"expected the green goal cloud, found {green.sum()} green pixels"
    rows, cols = np.nonzero(green)
    assert 0.2 < cols.mean() / shown.shape[1] < 0.8 and 0.15 < rows.mean() / shown.shape[0] < 0.85, \
        "the view should open framed on the tissue (goal cloud near the middle)"
    # Control: without the goal cloud, the page has (next to) no such green.
    meshcat.SetProperty(overlay.style.path("goal_cloud"), "visible", False)
    hidden = screenshot(meshcat.web_url(), tmp_path / "hidden.png", budget_ms=4000)
    assert green_mask(hidden).sum() < 0.05 * green.sum() and tissue_mask(hidden).sum() > 3000


# --------------------------------------------------------------------------------------
# The CLI: --record and --meshcat-wait.


def test_sim_cli_records_and_waits_until_interrupted(tmp_path):
    html = tmp_path / "cli.html"
    command = [sys.executable, "-m", "defgoal_sys.sim", "retraction", "--policy", "scripted", "--seed", "0",
               "--json", "--no-progress", "--record", str(html), "--meshcat-wait", "--meshcat-port", "7400",
               *COARSE_CLI]
    # A suite started in the background inherits SIGINT ignored; give the child the
    # default disposition so Ctrl-C (SIGINT) reaches it as it would from a terminal.
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"},
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        url, stderr_lines = None, []
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = process.stderr.readline()
            if not line:
                break
            stderr_lines.append(line)
            match = re.search(r"MeshCat: (http://\S+) \(serving until Ctrl-C\)", line)
            url = match.group(1) if match else None
        assert url is not None, "".join(stderr_lines[-30:])
        assert url.startswith("http://127.0.0.1:74")
        with urllib.request.urlopen(url, timeout=10) as response:  # still served after the episode
            assert response.status == 200
        process.send_signal(signal.SIGINT)
        stdout, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0
    result = json.loads(stdout.strip().splitlines()[-1])
    assert result["recording_html"] == str(html) and html.is_file()
    page = html.read_text()
    assert external_resource_urls(page) == []
    frames = len(set(re.findall(r"/recording/tissue/frame_\d+", "".join(
        command.decode("latin-1") for command in embedded_commands(page) if b"set_object" in command[:24]))))
    assert frames >= int(result["sim_time_s"] / 0.1)


def test_sim_cli_rejects_a_record_path_without_html_suffix(tmp_path, capsys):
    from defgoal_sys.sim import main

    assert main(["retraction", "--record", str(tmp_path / "episode.txt"), "--no-progress"]) == 2
    assert "--record expects a FILE.html path" in capsys.readouterr().err
