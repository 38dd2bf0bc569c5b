"""The web demo (``streamcache-vggt app``): served on a local port in the suite and driven through `gradio_client`.

The server runs in this process (Gradio's thread), on 127.0.0.1 and a free port, with a network guard that records
(and refuses) every connection or name lookup that is not for the loopback interface: the page must start and run
offline. Runs use the tiny fixture model (with well-posed cameras, so that every export works) and a generated clip;
what the page streams is compared with the pipeline run directly and with ``streamcache-vggt reconstruct``.
"""

from __future__ import annotations

import json
import re
import runpy
import socket
import threading
import time
import traceback
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from test_cli_reconstruct import HEIGHT, WIDTH, with_fixed_field_of_view, write_video

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTImageProcessor, StreamVGGTModel
from streamcache_vggt.app import BUSY_MESSAGE, RunGuard
from streamcache_vggt.app.blocks import WAITING_MESSAGE
from streamcache_vggt.app.figures import cache_chart, depth_image, enlarge, turbo
from streamcache_vggt.cli.main import build_parser, main
from streamcache_vggt.exports.visualization import render_triage_map
from streamcache_vggt.frame_sources import open_frame_source

# Gradio's queue (not this package) uses pandas options that pandas 3 deprecates.
pytestmark = pytest.mark.filterwarnings("ignore::pandas.errors.Pandas4Warning")

NUM_FRAMES = 7
REFRESH_EVERY = 3
PREVIEW_MAX_POINTS = 500
BUDGET = 400  # 100 tokens per global layer of the tiny model: evictions start after a few 17-token frames
OUTPUT_NAMES = ("status", "scene", "depth", "triage", "chart", "table", "summary", "ply", "glb", "colmap", "poses")
FRAME_STATUS = re.compile(r"^Frame (\d+)/(\d+) · ([\d.]+) frames/s · compressor (\w+)(?:, budget (\d+) tokens)?$")


def _is_loopback(host) -> bool:
    return host in ("localhost", "::1", "") or str(host).startswith("127.")


class NetworkGuard:
    """Refuses and records non-loopback connections and name lookups (with where they came from)."""

    def __init__(self) -> None:
        self.attempts: list[str] = []
        real_connect, real_getaddrinfo = socket.socket.connect, socket.getaddrinfo

        def connect(sock, address):
            host = address[0] if isinstance(address, tuple) else address
            if sock.family in (socket.AF_INET, socket.AF_INET6) and not _is_loopback(host):
                self.attempts.append(f"connect {address}\n{''.join(traceback.format_stack(limit=12))}")
                raise OSError(f"network access blocked in tests: {address}")
            return real_connect(sock, address)

        def getaddrinfo(host, *args, **kwargs):
            if host is not None and not _is_loopback(host):
                self.attempts.append(f"lookup {host}\n{''.join(traceback.format_stack(limit=12))}")
                raise socket.gaierror(f"name lookup blocked in tests: {host}")
            return real_getaddrinfo(host, *args, **kwargs)

        self.connect, self.getaddrinfo = connect, getaddrinfo


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("app-model")
    with_fixed_field_of_view(tiny_model).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def model(model_dir):
    return StreamVGGTModel.from_pretrained(model_dir).eval()


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("app-video") / "clip.mp4"
    write_video(path, NUM_FRAMES)
    return path


@pytest.fixture(scope="module")
def server(model, tmp_path_factory):
    """The app on 127.0.0.1:<free port>, under the network guard; yields (url, guard, work_dir, client factory)."""
    patch = pytest.MonkeyPatch()
    guard = NetworkGuard()
    patch.setenv("GRADIO_ANALYTICS_ENABLED", "False")
    patch.setenv("GRADIO_TEMP_DIR", str(tmp_path_factory.mktemp("gradio-cache")))
    patch.setattr(socket.socket, "connect", guard.connect)
    patch.setattr(socket, "getaddrinfo", guard.getaddrinfo)
    from streamcache_vggt.app import build_app

    work_dir = tmp_path_factory.mktemp("app-work")
    blocks = build_app(
        model,
        work_dir=work_dir,
        refresh_every=REFRESH_EVERY,
        preview_max_points=PREVIEW_MAX_POINTS,
        max_frames_limit=50,
    )
    try:
        _, url, _ = blocks.queue().launch(
            server_name="127.0.0.1", server_port=free_port(), prevent_thread_lock=True, quiet=True
        )
        startup_attempts = list(guard.attempts)
        # gradio_client (the test's side, not the app's) asks the Hub for an agent registry and sends usage
        # telemetry through huggingface_hub unless told to stay offline.
        import huggingface_hub.constants

        patch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
        patch.setattr(huggingface_hub.constants, "HF_HUB_DISABLE_TELEMETRY", True)
        from gradio_client import Client

        def new_client(download_dir: Path) -> Client:
            return Client(url, download_files=str(download_dir), verbose=False)

        yield {"url": url, "guard": guard, "startup": startup_attempts, "work_dir": work_dir, "client": new_client}
    finally:
        blocks.close()
        patch.undo()
    assert guard.attempts == [], "the app or its client tried to reach the network:\n" + "\n".join(guard.attempts)


@pytest.fixture(scope="module")
def client(server, tmp_path_factory):
    return server["client"](tmp_path_factory.mktemp("downloads"))


def submit(
    client,
    files=None,
    demo=False,
    compressor="evict",
    budget=BUDGET,
    stride=1,
    max_frames=NUM_FRAMES,
    input_size=56,
    conf="50%",
):
    from gradio_client import handle_file

    uploads = None if files is None else [handle_file(str(path)) for path in files]
    return client.submit(
        uploads, demo, compressor, budget, stride, max_frames, input_size, conf, api_name="/reconstruct"
    )


def named(outputs: tuple) -> dict:
    return dict(zip(OUTPUT_NAMES, outputs))


def download(value) -> Path | None:
    """The local file of a component value (a path, or an update dict carrying one)."""
    if isinstance(value, dict):
        value = value.get("value")
    return None if value is None else Path(value)


@pytest.fixture(scope="module")
def evict_run(client, video):
    job = submit(client, [video])
    job.result(timeout=300)
    return [named(outputs) for outputs in job.outputs()]


@pytest.fixture(scope="module")
def direct(model, video):
    """The same stream through the pipeline directly: per frame, the triage labels, depth and per-layer stats."""
    processor = StreamVGGTImageProcessor.from_model_config(model.config, mode="crop", target_size=56)
    pipe = StreamingReconstructionPipeline(model=model, image_processor=processor, device=model.device)
    results = pipe(open_frame_source(video), compressor="evict", budget=BUDGET)
    pipe.session.cache.triage_layer = model.config.depth // 2
    frames = []
    for result in results:
        cache = pipe.session.cache
        frames.append(
            {
                "result": result,
                "labels": cache.last_triage_map[0, -1].clone(),
                "rows": [
                    [s.layer, s.stored, s.stored - s.retained, s.budget, s.merged, s.evicted] for s in cache.last_stats
                ],
            }
        )
    return frames


@pytest.fixture(scope="module")
def cli_exports(model_dir, video, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-out")
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), "--compressor", "evict"]
    argv += ["--budget", str(BUDGET), "--export", "ply,glb,colmap,poses", "--conf-threshold", "50%", "--no-progress"]
    assert main(argv) == 0
    return out


# -- startup ---------------------------------------------------------------------------------------------------------


def test_the_app_starts_offline(server):
    assert server["url"].startswith("http://127.0.0.1:")
    assert server["startup"] == [], "startup tried to reach the network:\n" + "\n".join(server["startup"])


def test_the_api_exposes_one_reconstruct_endpoint(client):
    api = client.view_api(print_info=False, return_format="dict")
    endpoint = api["named_endpoints"]["/reconstruct"]
    assert [parameter["parameter_name"] for parameter in endpoint["parameters"]] == [
        "files",
        "demo",
        "compressor_name",
        "budget_value",
        "stride_value",
        "max_frames_value",
        "input_size_value",
        "conf_value",
    ]
    assert len(endpoint["returns"]) == len(OUTPUT_NAMES)


# -- a run: streamed updates ------------------------------------------------------------------------------------------


def test_a_run_streams_one_update_per_frame(evict_run):
    assert evict_run[0]["status"] == "Starting..."
    frame_updates = [update for update in evict_run if FRAME_STATUS.match(update["status"] or "")]
    statuses = [FRAME_STATUS.match(update["status"]).groups() for update in frame_updates]
    assert [int(done) for done, *_ in statuses] == list(range(1, NUM_FRAMES + 1))
    assert all(
        int(total) == NUM_FRAMES and name == "evict" and int(budget) == BUDGET for _, total, _, name, budget in statuses
    )
    assert all(float(fps) > 0 for _, _, fps, _, _ in statuses)
    final = evict_run[-1]["status"]
    assert re.match(
        rf"^Done: {NUM_FRAMES} frames in [\d.]+ s \([\d.]+ frames/s\) · compressor evict, budget {BUDGET}", final
    )


def test_depth_and_triage_maps_are_the_pipelines(evict_run, direct):
    frame_updates = [update for update in evict_run if FRAME_STATUS.match(update["status"] or "")]
    assert len(frame_updates) == len(direct) == NUM_FRAMES
    saw_eviction = False
    for update, expected in zip(frame_updates, direct):
        result = expected["result"]
        depth = np.asarray(Image.open(download(update["depth"])).convert("RGB"))
        assert depth.shape == (HEIGHT * 6, WIDTH * 6, 3)  # enlarged 6x (nearest) for the page
        np.testing.assert_array_equal(depth, np.asarray(enlarge(depth_image(result["depth"], result["depth_conf"]))))
        triage = np.asarray(Image.open(download(update["triage"])).convert("RGB"))
        np.testing.assert_array_equal(
            triage, np.asarray(enlarge(render_triage_map(result["image"], expected["labels"])))
        )
        saw_eviction |= bool((expected["labels"] == 2).any())
    assert saw_eviction, "the budget should make the cache evict tokens of some frame"


def test_the_cache_panel_reports_the_caches_numbers(evict_run, direct, model):
    frame_updates = [update for update in evict_run if FRAME_STATUS.match(update["status"] or "")]
    layers = model.config.depth
    for index, (update, expected) in enumerate(zip(frame_updates, direct), start=1):
        table = update["table"]
        assert table["headers"] == ["layer", "stored", "protected", "budget", "merged", "evicted"]
        assert [[int(value) for value in row] for row in table["data"]] == expected["rows"]
        stored = sum(row[1] for row in expected["rows"])
        assert update["summary"].startswith(f"Cache after frame {index}: **{stored}** tokens stored over {layers}")
        chart = Image.open(download(update["chart"]))
        assert chart.size == (560, 260)
    final_rows = direct[-1]["rows"]
    # Per-layer budgets are allocated dynamically and add up to the budget; no layer holds more than its own.
    assert BUDGET - layers <= sum(row[3] for row in final_rows) <= BUDGET
    assert all(row[1] <= row[3] for row in final_rows)
    assert sum(row[5] for frame in direct for row in frame["rows"]) > 0  # tokens were evicted along the way


def test_the_3d_view_refreshes_every_n_frames_with_capped_points(evict_run):
    refreshed = [(index, update) for index, update in enumerate(evict_run) if isinstance(update["scene"], str)]
    frames_at_refresh = []
    for _, update in refreshed:
        match = FRAME_STATUS.match(update["status"])
        frames_at_refresh.append(int(match.group(1)) if match else NUM_FRAMES)
    # every REFRESH_EVERY frames, and once more after the last frame when it is not a multiple
    assert frames_at_refresh == [3, 6, NUM_FRAMES]
    for frames, (_, update) in zip(frames_at_refresh, refreshed):
        scene = trimesh.load(download(update["scene"]), file_type="glb")
        assert len(scene.geometry["cameras"].vertices) == 5 * frames
        assert 0 < len(scene.geometry["points"].vertices) <= PREVIEW_MAX_POINTS


def test_the_final_update_offers_the_clis_exports(evict_run, cli_exports):
    final = evict_run[-1]
    ply, glb = download(final["ply"]), download(final["glb"])
    assert ply.name == "points.ply" and ply.read_bytes() == (cli_exports / "points.ply").read_bytes()
    assert glb.name == "scene.glb" and glb.read_bytes() == (cli_exports / "scene.glb").read_bytes()
    with zipfile.ZipFile(download(final["colmap"])) as archive:
        names = sorted(archive.namelist())
        expected = sorted(
            p.relative_to(cli_exports).as_posix() for p in (cli_exports / "colmap").rglob("*") if p.is_file()
        )
        assert names == expected and "colmap/sparse/0/cameras.txt" in names
        for name in names:
            assert archive.read(name) == (cli_exports / name).read_bytes(), name
    with zipfile.ZipFile(download(final["poses"])) as archive:
        assert sorted(archive.namelist()) == ["poses.json", "trajectory_tum.txt"]
        poses = json.loads(archive.read("poses.json"))
        assert poses == json.loads((cli_exports / "poses.json").read_text())
        assert archive.read("trajectory_tum.txt") == (cli_exports / "trajectory_tum.txt").read_bytes()
    assert len(poses["frames"]) == NUM_FRAMES
    for name in ("ply", "glb", "colmap", "poses"):
        assert final[name]["visible"] is True


def test_runs_leave_no_temporary_files(evict_run, server):
    # The run folder (uploads, previews, exports) is removed when the run ends; the page got copies.
    assert list(server["work_dir"].iterdir()) == []


# -- errors -----------------------------------------------------------------------------------------------------------


def app_error(job) -> str:
    from gradio_client.exceptions import AppError

    with pytest.raises(AppError) as raised:
        job.result(timeout=120)
    return str(raised.value)


def cli_error(argv, capsys) -> str:
    assert main(argv) == 2
    stderr = capsys.readouterr().err
    prefix = "streamcache-vggt reconstruct: error: "
    lines = [line for line in stderr.splitlines() if line.startswith(prefix)]  # besides transformers' loading bar
    assert len(lines) == 1 and "Traceback" not in stderr
    return lines[0][len(prefix) :]


def test_a_bad_upload_gets_the_clis_error_in_the_page(client, model_dir, tmp_path, monkeypatch, capsys):
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    monkeypatch.chdir(tmp_path)  # the CLI names the file as the user typed it; the page as it was uploaded
    expected = cli_error(["reconstruct", "clip.mp4", "--model", str(model_dir), "--out", "out"], capsys)
    assert expected.startswith("Cannot open video 'clip.mp4': ")
    job = submit(client, [bad])
    assert app_error(job) == expected
    last = named(job.outputs()[-1])
    assert last["status"] == f"**Error:** {expected}"  # also shown in the page's status line, not as a traceback


def test_a_budget_too_small_gets_the_clis_error(client, video, model_dir, tmp_path, capsys):
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path), "--compressor", "evict"]
    expected = cli_error([*argv, "--budget", "40", "--no-progress"], capsys)
    assert expected.startswith("cache budget 40 is too small for this stream")
    assert app_error(submit(client, [video], budget=40)) == expected


@pytest.mark.parametrize(
    "files, message",
    [
        (None, "Nothing to reconstruct: upload a video or a set of images, or choose the demo sequence."),
        (["clip.mp4", "a.png"], "Upload either one video or a set of images, not both or several videos (got 2 files,"),
        (["a.png", "notes.txt"], None),  # images plus a stray file: the stray file is left out, with a note
    ],
)
def test_upload_sets_are_validated(client, video, tmp_path, files, message):
    paths = None
    if files is not None:
        paths = []
        for name in files:
            path = tmp_path / name
            if name.endswith(".mp4"):
                path.write_bytes(video.read_bytes())
            elif name.endswith(".png"):
                Image.fromarray(np.full((HEIGHT, WIDTH, 3), 120, np.uint8)).save(path)
            else:
                path.write_text("not an image")
            paths.append(path)
    job = submit(client, paths, max_frames=2)
    if message is None:
        job.result(timeout=120)
        final = named(job.outputs()[-1])["status"]
        assert final.startswith("Done: 1 frames")
        assert "left out 1 file(s) without an image extension: notes.txt" in final
    else:
        assert app_error(job).startswith(message)


def test_options_are_validated_like_the_cli(client, video):
    assert app_error(submit(client, [video], conf="lots")) == (
        "--conf-threshold must be a percentile like '50%' or a number like 3.0, got 'lots'"
    )
    assert app_error(submit(client, [video], input_size=50)) == (
        "The input size must be a multiple of the patch size 14 and at least 28, got 50."
    )


# -- sessions ----------------------------------------------------------------------------------------------------------


def test_one_run_per_session_and_other_sessions_wait(server, video, monkeypatch, tmp_path):
    """While a run is held inside its first frame: the same session is told it is busy; another session waits."""
    from streamcache_vggt.app import runner

    entered, release = threading.Event(), threading.Event()
    original = runner.depth_image

    def held_depth_image(*args, **kwargs):
        entered.set()
        assert release.wait(timeout=120), "the test never released the run"
        return original(*args, **kwargs)

    monkeypatch.setattr(runner, "depth_image", held_depth_image)
    first_client = server["client"](tmp_path / "a")
    other_client = server["client"](tmp_path / "b")
    first = submit(first_client, [video], max_frames=2)
    try:
        assert entered.wait(timeout=120), "the first run never started"
        assert app_error(submit(first_client, [video], max_frames=2)) == BUSY_MESSAGE
        other = submit(other_client, [video], max_frames=2)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(out[0] == WAITING_MESSAGE for out in other.outputs()):
            time.sleep(0.1)
        assert any(out[0] == WAITING_MESSAGE for out in other.outputs())
    finally:
        release.set()
    first.result(timeout=120)
    other.result(timeout=120)
    assert named(first.outputs()[-1])["status"].startswith("Done: 2 frames")
    assert named(other.outputs()[-1])["status"].startswith("Done: 2 frames")
    # and the session can run again once its run is over
    again = submit(first_client, [video], max_frames=1)
    again.result(timeout=120)
    assert named(again.outputs()[-1])["status"].startswith("Done: 1 frames")


def test_stop_frees_the_session_and_the_run_folder(server, video, monkeypatch, tmp_path):
    """Cancelling a run (the Stop button) ends its generator: the session may run again, its folder is gone."""
    from streamcache_vggt.app import runner

    entered, release = threading.Event(), threading.Event()
    original = runner.depth_image

    calls = []

    def held_depth_image(*args, **kwargs):
        calls.append(1)
        entered.set()
        release.wait(timeout=120)
        return original(*args, **kwargs)

    monkeypatch.setattr(runner, "depth_image", held_depth_image)
    session_client = server["client"](tmp_path)
    job = submit(session_client, [video], max_frames=NUM_FRAMES)
    assert entered.wait(timeout=120), "the run never started"
    assert len(list(server["work_dir"].iterdir())) == 1  # the run's folder
    # Gradio cancels a run between two steps: the cancel request returns once the current step (held here) ends.
    stopper = threading.Thread(target=job.cancel)
    stopper.start()
    time.sleep(0.5)
    release.set()
    stopper.join(timeout=120)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and list(server["work_dir"].iterdir()):
        time.sleep(0.1)
    assert list(server["work_dir"].iterdir()) == []
    assert len(calls) < NUM_FRAMES  # the stream stopped, it did not run to its end
    assert not any(str(outputs[0]).startswith("Done:") for outputs in job.outputs())
    monkeypatch.setattr(runner, "depth_image", original)
    again = submit(session_client, [video], max_frames=1)
    again.result(timeout=120)
    assert named(again.outputs()[-1])["status"].startswith("Done: 1 frames")


def test_run_guard():
    guard = RunGuard(max_concurrent_runs=2)
    assert guard.claim("a") and not guard.claim("a") and guard.claim("b")
    assert guard.is_running("a")
    guard.release("a")
    assert not guard.is_running("a") and guard.claim("a")
    with pytest.raises(ValueError, match="max_concurrent_runs"):
        RunGuard(0)


# -- the demo sequence ------------------------------------------------------------------------------------------------


def test_the_demo_sequence_is_rendered_on_demand(client):
    job = submit(client, None, demo=True, max_frames=3, stride=2, compressor="none")
    job.result(timeout=300)
    outputs = [named(out) for out in job.outputs()]
    assert outputs[1]["status"].startswith("Preparing the demo sequence")
    assert outputs[-1]["status"].startswith("Done: 3 frames")
    with zipfile.ZipFile(download(outputs[-1]["poses"])) as archive:
        poses = json.loads(archive.read("poses.json"))
    # stride 2 over the rendered demo_000000.png, demo_000001.png, ...
    assert [frame["name"] for frame in poses["frames"]] == ["demo_000000.png", "demo_000002.png", "demo_000004.png"]
    statuses = [FRAME_STATUS.match(out["status"] or "") for out in outputs]
    assert [(match.group(1), match.group(4), match.group(5)) for match in statuses if match] == [
        ("1", "none", None),
        ("2", "none", None),
        ("3", "none", None),
    ]


# -- pictures ---------------------------------------------------------------------------------------------------------


def test_cache_chart_draws_stored_protected_and_budget():
    chart = np.asarray(cache_chart([100, 50], [20, 0], [100, 100], title="t"))
    assert chart.shape == (260, 560, 3)

    # plot area: x from 58 to 548, y from 50 (top) to 226 (bottom); top value = 100 * 1.08
    def y_of(value):
        return int(round(226 - (226 - 50) * value / 108))

    bar0, bar1 = int(58 + 245 * 0.5), int(58 + 245 * 1.5)
    assert tuple(chart[y_of(10), bar0]) == (40, 90, 255)  # protected part of layer 0
    assert tuple(chart[y_of(60), bar0]) == (0, 200, 0)  # retained part of layer 0
    assert tuple(chart[y_of(25), bar1]) == (0, 200, 0)
    assert tuple(chart[y_of(75), bar1]) == (255, 255, 255)  # above layer 1's 50 tokens
    budget_rows = [y for y in range(50, 226) if tuple(chart[y, bar1]) == (20, 20, 20)]
    assert budget_rows and abs(np.mean(budget_rows) - y_of(100)) <= 1.5
    with pytest.raises(ValueError, match="one entry per layer"):
        cache_chart([1, 2], [0], [None, None], title="t")


def test_enlarge_keeps_pixels_and_whole_factors():
    image = Image.fromarray(np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3))
    big = enlarge(image, width=10)
    assert big.size == (9, 6)  # factor round(10 / 3) = 3
    np.testing.assert_array_equal(np.asarray(big)[::3, ::3], np.asarray(image))
    assert enlarge(image, width=3) is image


def test_depth_image_colours_inverse_depth_with_turbo():
    depth = np.array([[1.0, 2.0, 4.0], [8.0, np.nan, -1.0]])
    image = np.asarray(depth_image(depth))
    inverse = np.array([1.0, 0.5, 0.25, 0.125])
    low, high = np.percentile(inverse, [2.0, 98.0])
    expected = turbo((inverse - low) / (high - low))
    np.testing.assert_array_equal(image.reshape(-1, 3)[:4], expected)
    assert tuple(image[1, 1]) == (0, 0, 0) and tuple(image[1, 2]) == (0, 0, 0)  # invalid depth is black
    near, middle = image[0, 0].astype(int), turbo(0.2).astype(int)
    assert near[0] > 3 * near[2] and middle[2] > 3 * middle[0]  # near is red, farther is blue
    with pytest.raises(ValueError, match=r"\[H, W\] depth map"):
        depth_image(np.zeros((2, 2, 1)))


# -- the command line and the Space -----------------------------------------------------------------------------------


def test_cli_defaults_to_the_demo_model_through_the_clis_model_loading(model, monkeypatch, capsys):
    import gradio as gr

    from streamcache_vggt.hub import loading as model_loading

    args = build_parser().parse_args(["app"])
    assert (args.model, args.host, args.port, args.share, args.device) == ("demo", "127.0.0.1", 7860, False, "auto")
    loaded, launched = [], []
    monkeypatch.setattr(model_loading, "load_model", lambda spec, **kw: loaded.append((spec, kw)) or model)
    monkeypatch.setattr(gr.Blocks, "launch", lambda self, **kw: launched.append((self, kw)))
    assert main(["app", "--device", "cpu", "--port", "7999", "--host", "127.0.0.1"]) == 0
    assert loaded[0][0] == "demo" and loaded[0][1]["device"] == torch.device("cpu")
    blocks, options = launched[0]
    assert isinstance(blocks, gr.Blocks)
    assert options == {"server_name": "127.0.0.1", "server_port": 7999, "share": False}
    assert "serving demo on cpu, float32" in capsys.readouterr().out


def test_cli_reports_a_missing_model_in_one_line(tmp_path, capsys):
    assert main(["app", "--model", str(tmp_path / "missing-model")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("streamcache-vggt app: error: Model ")
    assert main(["app", "--port", "0"]) == 2
    assert capsys.readouterr().err.strip() == "streamcache-vggt app: error: --port must be in 1..65535, got 0"


def test_write_space_app_builds_the_demo(model_dir, tmp_path, monkeypatch):
    import gradio as gr

    monkeypatch.setenv("GRADIO_ANALYTICS_ENABLED", "False")  # app.py sets it (setdefault); keep the process clean
    monkeypatch.delenv("STREAMCACHE_VGGT_MODEL", raising=False)
    from streamcache_vggt.hub.export import write_space_app

    files = write_space_app(tmp_path / "space", str(model_dir), title="Tiny demo", license="cc-by-nc-sa-4.0")
    assert [path.name for path in files] == ["app.py", "requirements.txt", "README.md"]
    readme = (tmp_path / "space" / "README.md").read_text()
    front_matter = readme.split("---\n")[1].splitlines()
    assert front_matter == [
        "title: Tiny demo",
        "sdk: gradio",
        f"sdk_version: {gr.__version__}",
        "app_file: app.py",
        "license: cc-by-nc-sa-4.0",
    ]
    assert (tmp_path / "space" / "requirements.txt").read_text() == "streamcache-vggt[app]\n"
    # The Space's app.py loads the model and builds the page (run as a module, so it does not launch).
    namespace = runpy.run_path(str(tmp_path / "space" / "app.py"), run_name="space_app")
    assert isinstance(namespace["demo"], gr.Blocks) and namespace["MODEL"] == str(model_dir)
    assert namespace["demo"].title == "Tiny demo"
    with pytest.raises(ValueError, match="model_id"):
        write_space_app(tmp_path / "other", "")


def test_the_hub_core_does_not_import_the_app():
    """No module that remote code copies imports the app package or Gradio (checked on the source, statically)."""
    import ast

    import streamcache_vggt
    from streamcache_vggt.hub.export import hub_code_files

    package_dir = Path(streamcache_vggt.__file__).parent
    offenders = []
    for name in hub_code_files():
        tree = ast.parse((package_dir / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                modules = [("." * node.level) + (node.module or "")]
            elif isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            else:
                continue
            offenders += [
                f"{name}: {module}"
                for module in modules
                if module.split(".")[-1] in ("app", "gradio")
                or module.startswith((".app", "gradio", "streamcache_vggt.app"))
            ]
    assert "modeling_streamvggt.py" in hub_code_files() and offenders == []


# -- defaults for a newcomer ------------------------------------------------------------------------------------------


def _demo_checkbox_and_budget_info(model, tmp_path):
    import gradio as gr

    from streamcache_vggt.app import build_app

    blocks = build_app(model, work_dir=tmp_path, delete_cache=None)
    checkboxes = [block for block in blocks.blocks.values() if isinstance(block, gr.Checkbox)]
    numbers = [block for block in blocks.blocks.values() if isinstance(block, gr.Number)]
    assert len(checkboxes) == 1 and len(numbers) == 1
    return checkboxes[0].value, numbers[0].value, numbers[0].info


def test_the_demo_sequence_starts_ticked_with_the_demo_model_only(model, tmp_path):
    from streamcache_vggt.hub.loading import load_model

    ticked, budget, info = _demo_checkbox_and_budget_info(load_model("demo"), tmp_path / "demo")
    assert ticked is True and budget == 1280
    assert "1,280 tokens, 320 per global layer" in info and "200,000" in info
    ticked, budget, _ = _demo_checkbox_and_budget_info(model, tmp_path / "tiny")
    assert ticked is False and budget == model.config.cache_config.budget


@pytest.mark.slow  # a real process (Gradio's import and start-up): SIGTERM's default action skips atexit
def test_sigterm_stops_the_app_and_removes_its_temporary_folder(model_dir, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    temporary = tmp_path / "tmp"
    temporary.mkdir()
    port = free_port()
    env = dict(os.environ, TMPDIR=str(temporary), GRADIO_ANALYTICS_ENABLED="False")
    command = [sys.executable, "-m", "streamcache_vggt.cli.main", "app", "--model", str(model_dir), "--port", str(port)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and process.poll() is None:
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        assert process.poll() is None, process.communicate()[0]
        assert [path.name for path in temporary.glob("streamcache-vggt-app-*")]  # the app's folder while it runs
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 128 + signal.SIGTERM, output
    assert "Traceback" not in output
    assert list(temporary.glob("streamcache-vggt-app-*")) == []
