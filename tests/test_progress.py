"""Progress tells the truth (issue 20 item 6): ``demo``, ``reconstruct`` and the app move their progress once per
frame, as the frame is streamed, whatever the input type (a list of frames included).

Every test counts the model's streaming steps and records that count at each progress tick: a truthful bar ticks at
1, 2, ..., N steps; a bar fed by an eager list ticks N times at N steps.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from test_cli_reconstruct import HEIGHT, WIDTH, with_fixed_field_of_view, write_video

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.cli.main import main


class StepCounter:
    """Counts `StreamVGGTModel.forward` calls (one per streamed frame)."""

    def __init__(self, monkeypatch) -> None:
        self.steps = 0
        forward = StreamVGGTModel.forward

        def counted(model, *args, **kwargs):
            self.steps += 1
            return forward(model, *args, **kwargs)

        monkeypatch.setattr(StreamVGGTModel, "forward", counted)


@pytest.fixture
def progress(monkeypatch):
    """``(counter, ticks)``: the steps done at each ``tqdm.update`` of the commands' progress bars."""
    import tqdm.auto

    counter = StepCounter(monkeypatch)
    ticks: list[int] = []

    class RecordingBar(tqdm.auto.tqdm):  # silent; other bars (transformers' weight loading) work as usual
        def __init__(self, *args, **kwargs) -> None:
            self.command_bar = kwargs.get("desc") in ("demo", "reconstruct")
            super().__init__(*args, **{**kwargs, "disable": True})

        def update(self, n: float | None = 1) -> bool | None:
            if self.command_bar:
                ticks.extend([counter.steps] * int(n or 0))
            return super().update(n)

    monkeypatch.setattr(tqdm.auto, "tqdm", RecordingBar)
    return counter, ticks


def test_demo_ticks_once_per_streamed_frame(progress, tmp_path):
    counter, ticks = progress
    assert main(["demo", "--out", str(tmp_path / "demo"), "--frames", "3", "--export", "poses"]) == 0
    assert counter.steps == 3
    assert ticks == [1, 2, 3]  # before the fix: [3, 3, 3] (the list input was streamed whole first)


def test_reconstruct_ticks_once_per_streamed_frame(progress, tiny_model, tmp_path):
    counter, ticks = progress
    video = tmp_path / "clip.mp4"
    write_video(video, 4)
    model_dir = tmp_path / "model"
    with_fixed_field_of_view(tiny_model).save_pretrained(model_dir)
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(tmp_path / "out"), "--export", "poses"]
    assert main([*argv, "--compressor", "none"]) == 0
    assert counter.steps == 4 and ticks == [1, 2, 3, 4]


def test_the_app_updates_once_per_streamed_frame_for_a_list_input(monkeypatch, tiny_model, tmp_path):
    from streamcache_vggt.app.runner import RunOptions, stream_reconstruction

    counter = StepCounter(monkeypatch)
    rng = np.random.default_rng(0)
    frames = [Image.fromarray(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)) for _ in range(3)]
    model = with_fixed_field_of_view(tiny_model)
    options = RunOptions(compressor="none", refresh_every=10, preview_max_points=100)
    seen = [(update.frames_done, counter.steps, update.done) for update in
            stream_reconstruction(model, frames, options, tmp_path / "run", total_frames=3)]
    assert seen == [(1, 1, False), (2, 2, False), (3, 3, False), (3, 3, True)]
