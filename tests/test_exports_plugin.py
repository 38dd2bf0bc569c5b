"""A plug-in export format (issue 20 item 3): declared in this file alone — one `Exporter` entry with its per-frame
writer and its files — ``reconstruct --export`` lists it, writes it frame by frame while streaming, recognises its
files in a reused folder and cleans them with ``--overwrite``. No file of the package names it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_cli_reconstruct import with_fixed_field_of_view, write_video

from streamcache_vggt import StreamVGGTModel
from streamcache_vggt.cli.main import build_parser, main
from streamcache_vggt.exports import EXPORTERS, Exporter, FrameWriter, invert_extrinsics, register_exporter

NUM_FRAMES = 4
WHOLE_SCENE = "centres.xyz"
PER_FRAME = "centres_stream.txt"


def camera_centres(extrinsics: np.ndarray) -> np.ndarray:
    """``[S, 3]`` camera centres (world) of camera-from-world ``[S, 3, 4]`` extrinsics."""
    return invert_extrinsics(np.asarray(extrinsics, dtype=np.float64))[:, :3, 3]


def write_centres(recon, out_dir) -> list[Path]:
    """The whole-scene product: every camera centre, one ``x y z`` line per frame."""
    path = Path(out_dir) / WHOLE_SCENE
    np.savetxt(path, camera_centres(np.asarray(recon.extrinsics)), fmt="%.9f")
    return [path]


class CentreLines(FrameWriter):
    """The per-frame product: ``index x y z`` appended (and flushed) as each frame arrives."""

    model_steps_at_frame: list[int] = []  # the model's streaming steps done when each frame was written

    def start(self) -> None:
        self.handle = open(self.out_dir / PER_FRAME, "w")

    def keep(self, record) -> None:
        self._write(record)

    def add_frame(self, record, arrays) -> None:
        self._write(record)
        CentreLines.model_steps_at_frame.append(ModelSteps.count)

    def _write(self, record) -> None:
        x, y, z = camera_centres(np.asarray(record["extrinsics"])[None])[0]
        self.handle.write(f"{record['index']} {x:.9f} {y:.9f} {z:.9f}\n")
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


class ModelSteps:
    count = 0


@pytest.fixture
def centres_format(monkeypatch):
    """The format registered for one test (and removed after it, so that ``all`` elsewhere keeps its meaning)."""
    forward = StreamVGGTModel.forward

    def counted(model, *args, **kwargs):
        ModelSteps.count += 1
        return forward(model, *args, **kwargs)

    monkeypatch.setattr(StreamVGGTModel, "forward", counted)
    ModelSteps.count = 0
    CentreLines.model_steps_at_frame = []
    exporter = register_exporter(
        Exporter("centres", write_centres, "camera centres, one line per frame (centres.xyz)", False,
                 label="Camera centres", files=(WHOLE_SCENE, PER_FRAME), frame_writer=CentreLines)
    )
    yield exporter
    EXPORTERS.pop("centres")


def test_reconstruct_writes_a_plug_in_format_streamed(centres_format, tiny_model, tmp_path, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["reconstruct", "--help"])
    assert "among ply, glb, colmap, depth, poses, centres, or 'all'" in " ".join(capsys.readouterr().out.split())
    video = tmp_path / "clip.mp4"
    write_video(video, NUM_FRAMES)
    model_dir = tmp_path / "model"
    with_fixed_field_of_view(tiny_model).save_pretrained(model_dir)
    out = tmp_path / "out"
    argv = ["reconstruct", str(video), "--model", str(model_dir), "--out", str(out), "--compressor", "none",
            "--no-progress", "--export", "centres,poses"]
    assert main(argv) == 0
    assert "centres.xyz" in capsys.readouterr().out  # in the summary of written files

    # Streamed: frame t was written right after the model's step t, not after the stream.
    assert CentreLines.model_steps_at_frame == list(range(1, NUM_FRAMES + 1))
    poses = json.loads((out / "poses.json").read_text())["frames"]
    expected = np.array([frame["camera_to_world"] for frame in poses])[:, :3, 3]
    lines = (out / PER_FRAME).read_text().splitlines()
    assert [int(line.split()[0]) for line in lines] == list(range(NUM_FRAMES))
    np.testing.assert_allclose(np.array([line.split()[1:] for line in lines], dtype=float), expected, atol=1e-6)
    np.testing.assert_allclose(np.loadtxt(out / WHOLE_SCENE), expected, atol=1e-6)

    # Its files are outputs of the run: a reuse is refused naming them, --overwrite cleans them.
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "already holds the outputs of a previous run" in error and "centres.xyz" in error
    (out / WHOLE_SCENE).write_text("stale")
    assert main([*argv[:-1], "poses", "--overwrite"]) == 0
    assert not (out / WHOLE_SCENE).exists() and not (out / PER_FRAME).exists()
