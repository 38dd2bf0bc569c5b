"""The web demo (``streamcache-vggt app``): served on a local port in the suite and driven through `gradio_client`.

The server runs in this process (Gradio's thread), on 127.0.0.1 and a free port, with a network guard that records
(and refuses) every connection or name lookup that is not for the loopback interface: the page must start and run
offline. Runs use the tiny fixture model (with well-posed cameras, so that every export works) and a generated clip;
what the page streams is compared with the pipeline run directly and with ``streamcache-vggt reconstruct``.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
import traceback
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from test_cli_reconstruct import HEIGHT, WIDTH, with_fixed_field_of_view, write_video

from streamcache_vggt import StreamingReconstructionPipeline, StreamVGGTImageProcessor, StreamVGGTModel
from streamcache_vggt.app import BUSY_MESSAGE, RunGuard
from streamcache_vggt.app.blocks import WAITING_MESSAGE
from streamcache_vggt.app.figures import depth_image, enlarge
from streamcache_vggt.cli.main import main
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
