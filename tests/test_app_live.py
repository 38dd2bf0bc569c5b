"""The web demo's live-camera mode: `LiveRun` directly, and the page in a real headless Chromium with a fake camera.

The browser test needs no system package and no browser download: tests/browser/package.json pins puppeteer-core
and @sparticuz/chromium (a Chromium build shipped inside its npm tarball), which the README's set-up installs from
the npm registry (``npm ci --prefix tests/browser``); the test itself never goes to the network and fails, saying
so, when they are missing. Chromium's fake camera plays a .y4m file of rendered synthetic frames; the page is the
app served by this process on 127.0.0.1.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from PIL import Image
from test_app import free_port
from test_cli_reconstruct import with_fixed_field_of_view

from streamcache_vggt.app.live import LiveRun
from streamcache_vggt.app.runner import RunOptions
from streamcache_vggt.eval.scene_renderer import make_sequence
from streamcache_vggt.eval.synthetic_stream import write_y4m

pytestmark = pytest.mark.filterwarnings("ignore::pandas.errors.Pandas4Warning")

BROWSER_DIR = Path(__file__).resolve().parent / "browser"
READOUT = re.compile(r"(\d+) camera frames.*· (\d+) reconstructed \(([\d.]+)/s\) · (\d+) dropped")


@pytest.fixture(scope="module")
def model(tiny_model):
    return with_fixed_field_of_view(tiny_model).eval()


@pytest.fixture(scope="module")
def frames():
    return make_sequence(num_frames=24, height=48, width=64, seed=5).images


def _options(**overrides) -> RunOptions:
    values = dict(compressor="evict", budget=400, refresh_every=3, preview_max_points=500)
    return RunOptions(**{**values, **overrides})


def test_live_run_keeps_the_newest_frame_and_counts_the_dropped_ones(single_thread, model, frames, tmp_path):
    run = LiveRun(model, _options(), tmp_path)
    for image in frames:  # all at once: far faster than the model, so most wait-queue frames are replaced
        run.push(image)
    final = run.finish()
    stats = run.source.stats
    assert stats.received == len(frames)
    assert final.frames_done == stats.delivered >= 1
    assert stats.delivered + stats.dropped == stats.received
    assert set(final.exports) == {"ply", "glb", "colmap", "poses"}
    assert all(path.is_file() for path in final.exports.values())
    assert f"{final.frames_done} reconstructed" in run.readout() and f"{stats.dropped} dropped" in run.readout()


def test_live_run_ends_by_itself_at_max_frames(single_thread, model, frames, tmp_path):
    run = LiveRun(model, _options(max_frames=3), tmp_path)
    deadline = time.monotonic() + 120
    while not run.finished and time.monotonic() < deadline:
        run.push(Image.fromarray(frames[0]))
        time.sleep(0.02)
    assert run.finished
    final = run.finish()
    assert final.frames_done == 3 and "ended (max frames)" in run.readout()


# -- the page in a real browser ----------------------------------------------------------------------------------------


def _node_modules() -> Path:
    """tests/browser/node_modules, as the README's set-up installs it (a missing one fails, never skips)."""
    if shutil.which("node") is None:
        pytest.fail("The browser test needs Node.js (>= 20) on the PATH.", pytrace=False)
    modules = BROWSER_DIR / "node_modules"
    if not (modules / "@sparticuz" / "chromium").is_dir() or not (modules / "puppeteer-core").is_dir():
        pytest.fail(
            f"{modules} is missing puppeteer-core or @sparticuz/chromium: run the README's set-up (its last step is "
            "`npm ci --prefix tests/browser`).",
            pytrace=False,
        )
    return modules


@pytest.mark.slow
def test_webcam_mode_in_headless_chromium_with_a_fake_camera(model, frames, tmp_path, monkeypatch):
    _node_modules()
    camera = tmp_path / "camera.y4m"
    write_y4m(camera, frames, fps=10)
    monkeypatch.setenv("GRADIO_ANALYTICS_ENABLED", "False")
    monkeypatch.setenv("GRADIO_TEMP_DIR", str(tmp_path / "gradio"))
    from streamcache_vggt.app import build_app

    blocks = build_app(
        model, work_dir=tmp_path / "work", refresh_every=3, preview_max_points=500, default_max_frames=50
    )
    out = tmp_path / "browser"
    out.mkdir()
    try:
        _, url, _ = blocks.queue().launch(
            server_name="127.0.0.1", server_port=free_port(), prevent_thread_lock=True, quiet=True
        )
        completed = subprocess.run(
            ["node", str(BROWSER_DIR / "webcam.mjs"), url, str(camera), str(out), "4"],
            cwd=BROWSER_DIR,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        blocks.close()
    assert completed.stdout.strip(), completed.stderr[-3000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert "error" not in result, result["error"] + "\n" + completed.stderr[-2000:]

    # While streaming: frames arrived from the camera and were reconstructed; the readout counts them.
    received, done, rate, dropped = READOUT.search(result["live_readout"]).groups()
    assert int(done) >= 4 and int(received) >= int(done) + int(dropped) and float(rate) > 0
    status = re.search(r"Frame (\d+) · [\d.]+ frames/s · compressor (\w+)", result["live_status"])
    assert status and int(status.group(1)) >= 4 and status.group(2) == model.config.cache_config.compressor
    cache = re.search(r"Cache after frame (\d+)", result["cache_summary"] or "")
    assert cache and int(cache.group(1)) >= 4  # the cache panel follows the stream
    # After "Finish and export": the run's exports are offered, and the PLY downloads from the page.
    assert "Done:" in result["final_status"] and "ended (finished)" in result["final_readout"]
    assert result["status_after_wait"] == result["final_status"]  # no late refresh of the panels hid it
    assert {"Point cloud (PLY)", "Scene with cameras (GLB)", "COLMAP model (zip)"} <= set(result["downloads"])
    ply = Path(result["ply"]).read_bytes()
    assert ply.startswith(b"ply\n") and b"element vertex" in ply
    frames_done = int(re.search(r"Done: (\d+) frames", result["final_status"]).group(1))
    assert frames_done >= int(done)
    assert (out / "live.png").stat().st_size > 0
