"""Tests of the lazy frame sources (video via PyAV, image folders, globs, path lists)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from streamcache_vggt.frame_sources import (
    GlobFrameSource,
    ImageFilesFrameSource,
    ImageFolderFrameSource,
    VideoFrameSource,
    natural_sort_key,
    open_frame_source,
)

NUM_VIDEO_FRAMES = 12
FPS = 10


def _frame_pixels(index: int) -> np.ndarray:
    """A 64x48 frame whose red level encodes its index (20 * index), robust to lossy coding."""
    image = np.zeros((48, 64, 3), dtype=np.uint8)
    image[..., 0] = 20 * index
    return image


@pytest.fixture(scope="module")
def video_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    av = pytest.importorskip("av")  # optional dependency: only the video tests need it
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for index in range(NUM_VIDEO_FRAMES):
            frame = av.VideoFrame.from_ndarray(_frame_pixels(index), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _decoded_index(image: Image.Image) -> int:
    return int(round(np.asarray(image)[..., 0].mean() / 20))


@pytest.fixture()
def image_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for index in (1, 2, 10, 11, 3):  # written out of order; natural order is 1, 2, 3, 10, 11
        Image.fromarray(_frame_pixels(index)).save(folder / f"img_{index}.png")
    (folder / "notes.txt").write_text("not an image")
    (folder / ".hidden.png").write_bytes(b"")
    return folder


def test_natural_sort_key() -> None:
    names = ["f10.png", "f2.png", "F1.png", "f1b.png"]
    assert sorted(names, key=natural_sort_key) == ["F1.png", "f1b.png", "f2.png", "f10.png"]


def test_video_is_decoded_lazily_with_selection(video_path: Path) -> None:
    source = VideoFrameSource(video_path, stride=3, start=1, max_frames=3)
    assert source.num_frames == 3
    assert source.frame_size == (64, 48)
    iterator = source.iter_frames()
    first = next(iterator)  # a generator: nothing else decoded or kept
    rest = list(iterator)
    frames = [first, *rest]
    assert [frame.index for frame in frames] == [1, 4, 7]
    assert [_decoded_index(frame.image) for frame in frames] == [1, 4, 7]
    assert [frame.timestamp for frame in frames] == pytest.approx([0.1, 0.4, 0.7])
    assert [frame.name for frame in frames] == ["clip_000001", "clip_000004", "clip_000007"]
    assert all(frame.image.mode == "RGB" and frame.image.size == (64, 48) for frame in frames)


def test_video_all_frames_and_plain_iteration(video_path: Path) -> None:
    source = open_frame_source(video_path)
    assert isinstance(source, VideoFrameSource)
    images = list(source)
    assert len(images) == NUM_VIDEO_FRAMES
    assert [_decoded_index(image) for image in images] == list(range(NUM_VIDEO_FRAMES))
    assert len(list(source)) == NUM_VIDEO_FRAMES  # re-iterable


def test_video_start_past_end_is_a_clear_error(video_path: Path) -> None:
    source = VideoFrameSource(video_path, start=50)
    with pytest.raises(ValueError, match="No frame selected.*decoded 12 frames"):
        list(source)


def test_unreadable_and_missing_video(tmp_path: Path) -> None:
    pytest.importorskip("av")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"definitely not a video" * 20)
    with pytest.raises(ValueError, match="Cannot open video.*broken.mp4"):
        VideoFrameSource(broken)
    with pytest.raises(FileNotFoundError, match="missing.mp4"):
        open_frame_source(tmp_path / "missing.mp4")


def test_image_folder_natural_order_and_filtering(image_folder: Path) -> None:
    source = open_frame_source(image_folder)
    assert isinstance(source, ImageFolderFrameSource)
    frames = list(source.iter_frames())
    assert [frame.name for frame in frames] == ["img_1.png", "img_2.png", "img_3.png", "img_10.png", "img_11.png"]
    assert [_decoded_index(frame.image) for frame in frames] == [1, 2, 3, 10, 11]
    assert source.num_frames == 5


def test_image_folder_selection(image_folder: Path) -> None:
    source = ImageFolderFrameSource(image_folder, stride=2, start=1, max_frames=5)
    assert source.num_frames == 2
    assert [frame.name for frame in source.iter_frames()] == ["img_2.png", "img_10.png"]
    with pytest.raises(ValueError, match="No frame selected"):
        ImageFolderFrameSource(image_folder, start=5)


def test_glob_and_path_list(image_folder: Path) -> None:
    source = open_frame_source(str(image_folder / "img_1*"))
    assert isinstance(source, GlobFrameSource)
    assert [frame.name for frame in source.iter_frames()] == ["img_1.png", "img_10.png", "img_11.png"]

    paths = [image_folder / "img_11.png", image_folder / "img_2.png"]
    listed = open_frame_source(paths)
    assert isinstance(listed, ImageFilesFrameSource)
    assert [_decoded_index(image) for image in listed] == [11, 2]  # the given order is kept


def test_rgba_mode_is_preserved(tmp_path: Path) -> None:
    Image.new("RGBA", (8, 6), (10, 20, 30, 0)).save(tmp_path / "a.png")
    (image,) = list(open_frame_source(tmp_path))
    assert image.mode == "RGBA"


def test_corrupt_image_raise_or_skip(image_folder: Path, caplog: pytest.LogCaptureFixture) -> None:
    (image_folder / "img_4.png").write_bytes(b"\x89PNG\r\n\x1a\n corrupted")
    with pytest.raises(ValueError, match="img_4.png"):
        list(ImageFolderFrameSource(image_folder, on_error="raise"))

    with caplog.at_level(logging.WARNING):
        frames = list(ImageFolderFrameSource(image_folder, on_error="skip").iter_frames())
    assert [frame.name for frame in frames] == ["img_1.png", "img_2.png", "img_3.png", "img_10.png", "img_11.png"]
    assert "img_4.png" in caplog.text and "skipping" in caplog.text


def test_truncated_image_is_detected(tmp_path: Path) -> None:
    path = tmp_path / "cut.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(ValueError, match="cut.png"):
        list(open_frame_source(tmp_path))


def test_empty_sources_are_clear_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="No image files in folder"):
        open_frame_source(empty)
    with pytest.raises(ValueError, match="matches no image file"):
        open_frame_source(str(tmp_path / "*.jpg"))
    with pytest.raises(ValueError, match="No image files"):
        open_frame_source([])
    with pytest.raises(FileNotFoundError, match="neither an existing"):
        open_frame_source(tmp_path / "nothing_here")
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "x.jpg").write_bytes(b"nope")
    with pytest.raises(ValueError, match="could be read"):
        list(open_frame_source(only_bad, on_error="skip"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"stride": 0}, "stride"),
        ({"start": -1}, "start"),
        ({"max_frames": 0}, "max_frames"),
        ({"on_error": "x"}, "on_error"),
    ],
)
def test_invalid_selection_arguments(image_folder: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        open_frame_source(image_folder, **kwargs)


def test_missing_pyav_gives_install_hint(video_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "av":
            raise ImportError("No module named 'av'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match="pip install av"):
        VideoFrameSource(video_path)


def _write_noise_video(path: Path, num_frames: int) -> None:
    """Frames of random noise (large packets), so that cutting the file drops most of them."""
    import av

    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for index in range(num_frames):
            noise = np.random.default_rng(index).integers(0, 256, (48, 64, 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(noise, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_truncated_video_warns_with_both_frame_counts(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("av")
    path = tmp_path / "clip.avi"  # AVI stores its frame count in the header, which survives the cut
    _write_noise_video(path, 30)
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.4)])
    source = VideoFrameSource(path)
    assert source.num_frames == 30  # what the container announces
    with caplog.at_level(logging.WARNING):
        frames = list(source.iter_frames())
    assert 0 < len(frames) < 30
    assert f"announces 30 frames but only {len(frames)} could be decoded" in caplog.text
    assert "clip.avi" in caplog.text

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert len(list(VideoFrameSource(path, max_frames=1).iter_frames())) == 1
    assert caplog.text == ""  # stopping early on purpose is not a truncation


def test_after_continues_the_selection(video_path: Path, image_folder: Path) -> None:
    # Image lists: the next positions of the same arithmetic selection, without decoding the earlier images.
    source = ImageFolderFrameSource(image_folder, stride=2, max_frames=3)  # positions 0, 2, 4
    first = next(source.iter_frames())
    rest = source.after(first.index, done=1)
    assert [frame.name for frame in rest.iter_frames()] == ["img_3.png", "img_11.png"]
    assert rest.num_frames == 2
    assert source.after(4, done=3) is None and ImageFolderFrameSource(image_folder).after(4, done=5) is None
    # Videos: the frames after the given decoded index, within the original selection.
    video = VideoFrameSource(video_path, start=1, stride=3)  # frames 1, 4, 7, 10
    rest = video.after(4, done=2)
    assert [frame.index for frame in rest.iter_frames()] == [7, 10]
    assert rest.num_frames == 2
    assert VideoFrameSource(video_path, max_frames=2).after(1, done=2) is None


def test_hidden_image_files_are_skipped_with_a_warning_naming_them(
    image_folder: Path, caplog: pytest.LogCaptureFixture
) -> None:
    Image.fromarray(_frame_pixels(5)).save(image_folder / "..png", format="PNG")
    with caplog.at_level(logging.WARNING):
        source = open_frame_source(image_folder)
    assert source.num_frames == 5
    assert "Skipping 2 hidden image file(s)" in caplog.text and "'..png', '.hidden.png'" in caplog.text


def test_a_glob_through_symlink_loops_reads_each_image_once_and_ends_promptly(tmp_path: Path) -> None:
    import time

    images = tmp_path / "imgs"
    (images / "sub").mkdir(parents=True)
    for index, folder in enumerate((images, images, images / "sub")):
        Image.fromarray(_frame_pixels(index)).save(folder / f"frame_{index}.png")
    (images / "loop").symlink_to("..")  # back to the parent: glob.glob lists the tree again at every depth
    (images / "sub" / "l1").symlink_to(".")  # two self-links: glob.glob's walk grows exponentially
    (images / "sub" / "l2").symlink_to(".")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    Image.fromarray(_frame_pixels(7)).save(outside / "far.png")
    (images / "far").symlink_to(outside)  # a link to a folder that is no loop is still followed, once
    (images / "same.png").symlink_to(images / "frame_0.png")  # the same file under a second name: read once

    started = time.perf_counter()
    source = open_frame_source(str(images / "**" / "*.png"))
    assert time.perf_counter() - started < 5.0
    assert [path.relative_to(images).as_posix() for path in source.paths] == [
        "far/far.png",
        "frame_0.png",
        "frame_1.png",
        "sub/frame_2.png",
    ]
    assert [_decoded_index(image) for image in source] == [7, 0, 1, 2]
    # Without `**` no walk can loop; the second name of a file is still dropped.
    assert [path.name for path in open_frame_source(str(images / "*.png")).paths] == ["frame_0.png", "frame_1.png"]
