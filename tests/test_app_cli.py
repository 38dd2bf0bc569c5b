"""The web demo without a running server: its command line (``streamcache-vggt app``), the Space it writes, its
figures (cache chart, depth colours), its defaults for a newcomer and its shutdown on SIGTERM.

The served page itself (runs, errors, sessions) is tested in tests/test_app.py, the live camera in
tests/test_app_live.py.
"""

from __future__ import annotations

import runpy
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_app import free_port
from test_cli_reconstruct import with_fixed_field_of_view

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.app.figures import cache_chart, depth_image, enlarge, turbo
from streamcache_vggt.cli.main import build_parser, main

# Gradio's queue (not this package) uses pandas options that pandas 3 deprecates.
pytestmark = pytest.mark.filterwarnings("ignore::pandas.errors.Pandas4Warning")


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("app-model")
    with_fixed_field_of_view(tiny_model).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def model(model_dir):
    return StreamVGGTModel.from_pretrained(model_dir).eval()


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
    assert options == {"server_name": "127.0.0.1", "server_port": 7999, "share": False, "max_file_size": 500 * 10**6}
    assert "serving demo on cpu, float32" in capsys.readouterr().out


def test_uploads_are_limited_in_size_and_linked_not_copied(model, monkeypatch, tmp_path, capsys):
    import gradio as gr

    from streamcache_vggt.app import InputError, open_uploads
    from streamcache_vggt.app.inputs import parse_size
    from streamcache_vggt.hub import loading as model_loading

    assert [parse_size(text) for text in ("1000", "2MB", "1.5 GiB", "3kib")] == [1000, 2 * 10**6, 3 * 2**29, 3072]
    for bad in ("", "big", "5 parsecs", "0", "-1MB"):
        with pytest.raises(ValueError, match="expected a size"):
            parse_size(bad)
    launched = []
    monkeypatch.setattr(model_loading, "load_model", lambda spec, **kw: model)
    monkeypatch.setattr(gr.Blocks, "launch", lambda self, **kw: launched.append(kw))
    assert main(["app", "--device", "cpu", "--max-upload-size", "2MiB"]) == 0
    assert launched[0]["max_file_size"] == 2 * 2**20  # Gradio refuses a larger upload before storing it
    assert main(["app", "--max-upload-size", "lots"]) == 2
    assert capsys.readouterr().err.strip().endswith("--max-upload-size: expected a size such as 500MB, 2GiB or a "
                                                    "number of bytes, got 'lots'")  # fmt: skip

    upload = tmp_path / "upload" / "frame.png"
    upload.parent.mkdir()
    Image.fromarray(np.zeros((48, 64, 3), dtype=np.uint8)).save(upload)
    size = upload.stat().st_size
    with pytest.raises(InputError, match=f"limited to {size - 1:,} bytes a file .*frame.png \\({size:,} bytes\\)"):
        open_uploads([upload], tmp_path / "run-a", max_upload_bytes=size - 1)
    assert not (tmp_path / "run-a").exists()  # nothing stored for a refused upload
    source, _ = open_uploads([upload], tmp_path / "run-b", max_upload_bytes=size)
    stored = tmp_path / "run-b" / "input" / "frame.png"
    assert source.num_frames == 1 and stored.stat().st_ino == upload.stat().st_ino  # the upload, not a copy


def test_gradio_refuses_an_upload_over_the_limit_before_storing_it(model, monkeypatch, tmp_path):
    import urllib.error
    import urllib.request
    import uuid

    from streamcache_vggt.app import build_app

    monkeypatch.setenv("GRADIO_ANALYTICS_ENABLED", "False")
    blocks = build_app(model, work_dir=tmp_path / "work", max_upload_bytes=1000)
    _, url, _ = blocks.queue().launch(
        server_name="127.0.0.1", server_port=free_port(), prevent_thread_lock=True, quiet=True, max_file_size=1000
    )

    def upload(size: int) -> int:
        boundary = uuid.uuid4().hex
        head = f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="clip.mp4"\r\n\r\n'
        body = head.encode() + b"\0" * size + f"\r\n--{boundary}--\r\n".encode()
        request = urllib.request.Request(
            url + "gradio_api/upload", data=body, headers={"Content-Type": f"multipart/form-data; boundary={boundary}"}
        )
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                return response.status
        except urllib.error.HTTPError as error:
            return error.code

    try:
        assert upload(1000) == 200
        assert upload(1001) == 413  # the 2 GB POST of issue 30 was accepted and kept for an hour
    finally:
        blocks.close()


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
