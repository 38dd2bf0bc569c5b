"""Streamed exports: per-frame products as frames arrive, whole-scene products from the files, bounded memory.

The streamed path must write exactly the files of the in-memory `export_reconstruction`; one failing format must not
stop the others; output folders are checked before anything is written.
"""

from __future__ import annotations

import dataclasses
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_exports import _synthetic_reconstruction

from streamcache_vggt.exports import (
    ExportError,
    PointReservoir,
    Reconstruction,
    StreamingExport,
    check_output_dir,
    confidence_mask,
    export_reconstruction,
    resolve_conf_threshold,
)
from streamcache_vggt.exports.selection import order_statistics

ALL_FORMATS = "ply,glb,colmap,depth,poses"


def pipeline_results(recon: Reconstruction):
    """The per-frame dicts a `StreamingReconstructionPipeline` yields for the frames of ``recon``."""
    for index in range(recon.num_frames):
        yield {
            "frame_index": index,
            "name": recon.frame_names[index],
            "timestamp": None if recon.timestamps is None else float(recon.timestamps[index]),
            "source_index": 10 + index,
            "image": recon.images[index],
            "depth": recon.depth[index],
            "depth_conf": recon.depth_conf[index],
            "world_points": recon.world_points[index],
            "world_points_conf": recon.world_points_conf[index],
            "extrinsics": recon.extrinsics[index].astype(np.float32),
            "intrinsics": recon.intrinsics[index].astype(np.float32),
        }


def float32_cameras(recon: Reconstruction) -> Reconstruction:
    """The reconstruction with float32-valued cameras, as a model predicts them (what the pipeline hands over)."""
    return dataclasses.replace(
        recon,
        extrinsics=recon.extrinsics.astype(np.float32).astype(np.float64),
        intrinsics=recon.intrinsics.astype(np.float32).astype(np.float64),
    )


def stream_export(recon: Reconstruction, out: Path, **kwargs) -> tuple[StreamingExport, object]:
    export = StreamingExport(out, **kwargs)
    export.start()
    for result in pipeline_results(recon):
        export.add_frame(result)
    return export, export.finish()


def relative_files(root: Path, exclude: str | None = None) -> dict[str, bytes]:
    return {
        path.relative_to(root).as_posix(): path.read_bytes()
        for path in sorted(root.rglob("*"))
        if path.is_file() and (exclude is None or not path.relative_to(root).as_posix().startswith(exclude))
    }


@pytest.fixture(scope="module")
def recon() -> Reconstruction:
    return float32_cameras(_synthetic_reconstruction())


# ---------------------------------------------------------------------------------------------- selection


def test_percentile_over_chunks_is_exact_and_equals_confidence_mask():
    rng = np.random.default_rng(0)
    values = np.round(rng.normal(3.0, 2.0, size=5000), 1).astype(np.float32)  # many ties, negatives too
    values[::97] = np.nan
    chunks = np.array_split(values, 13)
    for percentile in (0.0, 12.5, 50.0, 73.3, 100.0):
        threshold = resolve_conf_threshold(f"{percentile}%", lambda: iter(chunks))
        finite = np.sort(values[np.isfinite(values)])
        np.testing.assert_allclose(threshold, np.percentile(finite, percentile), rtol=1e-6)
        np.testing.assert_array_equal(confidence_mask(values, f"{percentile}%"), values >= np.float64(threshold))
    count, (smallest, largest) = order_statistics(lambda: iter(chunks), [0, int(np.isfinite(values).sum()) - 1])
    assert (smallest, largest) == (float(np.nanmin(values)), float(np.nanmax(values)))
    assert resolve_conf_threshold("50%", lambda: iter([np.full(4, np.nan, np.float32)])) is None
    assert resolve_conf_threshold(2.5, lambda: iter([])) == 2.5


def test_reservoir_keeps_everything_below_the_cap_and_a_uniform_subset_above():
    items = np.arange(1000)
    below = PointReservoir(5000, seed=1)
    for chunk in np.array_split(items, 7):
        below.add(value=chunk)
    np.testing.assert_array_equal(below.result()["value"], items)

    one_chunk, many_chunks = PointReservoir(50, seed=3), PointReservoir(50, seed=3)
    one_chunk.add(value=items, twice=2 * items)
    for chunk in np.array_split(items, 37):
        many_chunks.add(value=chunk, twice=2 * chunk)
    kept = one_chunk.result()
    assert len(kept["value"]) == 50 and np.all(np.diff(kept["value"]) > 0)  # a subset, in stream order
    np.testing.assert_array_equal(kept["twice"], 2 * kept["value"])  # fields stay aligned
    np.testing.assert_array_equal(many_chunks.result()["value"], kept["value"])  # independent of the chunking

    counts = np.zeros(200)
    for seed in range(1500):
        reservoir = PointReservoir(20, seed=seed)
        for chunk in np.array_split(np.arange(200), 9):
            reservoir.add(value=chunk)
        counts[reservoir.result()["value"]] += 1
    expected = 1500 * 20 / 200  # every item is kept with probability 20 / 200
    assert abs(counts.mean() - expected) < 1e-9 and counts.std() < 1.3 * np.sqrt(expected * 0.9)
    assert abs(counts[:100].sum() - counts[100:].sum()) < 0.05 * counts.sum()  # early and late items alike


def test_the_point_selection_holds_27_bytes_per_point(recon, monkeypatch):
    """Issue 21: the capped reservoir of the point exports takes at most 32 bytes per point whatever the stream
    length: float32 xyz (12), uint8 rgb (3), float32 confidence (4) and one int64 key (8) for the frame, the pixel
    and the stream order."""
    import streamcache_vggt.exports.reconstruction as reconstruction

    made: list[PointReservoir] = []

    class Recording(PointReservoir):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(reconstruction, "PointReservoir", Recording)
    selected = recon.confident_points("35%", max_points=100)
    (reservoir,) = made
    assert reservoir.seen > 100 and len(selected["points"]) == 100
    assert reservoir._handed_over and reservoir.nbytes() == 0  # the arrays were handed over to the result
    fresh = PointReservoir(100)
    fresh.add(order=np.arange(3), points=np.zeros((3, 3), np.float32), colors=np.zeros((3, 3), np.uint8),
              confidence=np.zeros(3, np.float32))
    assert fresh.nbytes() == 100 * 27
    # frame and pixel come back from the key: the same as the map positions of the selected points
    assert selected["frame"].dtype == np.int64 and selected["pixel"].shape == (100, 2)
    assert np.all(np.diff(selected["frame"] * recon.height * recon.width + selected["pixel"][:, 1] * recon.width
                          + selected["pixel"][:, 0]) > 0)
    with pytest.raises(RuntimeError, match="once"):
        reservoir.result()


# ---------------------------------------------------------------------------------------------- streamed = in memory


def test_streamed_export_writes_the_files_of_the_in_memory_export(recon, tmp_path):
    options = {"ply": {"voxel_size": 0.3}, "colmap": {"max_points": 300}, "glb": {"max_points": 700}}
    export_reconstruction(recon, tmp_path / "memory", formats=ALL_FORMATS, conf_threshold="35%", options=options)
    _, outcome = stream_export(recon, tmp_path / "stream", formats=ALL_FORMATS, conf_threshold="35%", options=options)
    assert outcome.failures == {} and outcome.frames == recon.num_frames
    memory, streamed = relative_files(tmp_path / "memory"), relative_files(tmp_path / "stream", exclude="frame_store/")
    assert sorted(streamed) == sorted(memory)
    for name, content in memory.items():
        assert streamed[name] == content, name
    assert {path.relative_to(tmp_path / "stream").as_posix() for path in outcome.files} >= set(memory)
    records_file = tmp_path / "stream" / "frame_store" / "frames.jsonl"
    records = [json.loads(line) for line in records_file.read_text().splitlines()]
    assert [record["source_index"] for record in records] == [10, 11, 12]
    with np.load(tmp_path / "stream" / "frame_store" / "000001.npz") as chunk:
        assert sorted(chunk.files) == ["images", "world_points", "world_points_conf"]  # depth lives in depth/
        np.testing.assert_array_equal(chunk["world_points"], recon.world_points[1])


def test_depth_source_points_are_unprojected_from_the_chunks(recon, tmp_path):
    options = {"ply": {"source": "depth"}}
    export_reconstruction(recon, tmp_path / "memory", formats="ply", conf_threshold="50%", options=options)
    _, outcome = stream_export(recon, tmp_path / "stream", formats="ply", conf_threshold="50%", options=options)
    assert outcome.failures == {}
    assert (tmp_path / "stream" / "points.ply").read_bytes() == (tmp_path / "memory" / "points.ply").read_bytes()


def test_per_frame_products_are_on_disk_before_the_end(recon, tmp_path):
    export = StreamingExport(tmp_path, formats="depth,poses,colmap,ply", conf_threshold="50%")
    export.start()
    results = pipeline_results(recon)
    export.add_frame(next(results))
    export.add_frame(next(results))
    tum = (tmp_path / "trajectory_tum.txt").read_text().splitlines()
    assert tum[0].startswith("# timestamp") and len(tum) == 3
    assert sorted(path.name for path in (tmp_path / "depth").iterdir()) == [
        "img_0.npy", "img_0_conf.npy", "img_1.npy", "img_1_conf.npy"
    ]
    assert sorted(path.name for path in (tmp_path / "colmap" / "images").iterdir()) == ["img_0.png", "img_1.png"]
    assert len((tmp_path / "frame_store" / "frames.jsonl").read_text().splitlines()) == 2
    assert not (tmp_path / "points.ply").exists()  # whole-scene: built at the end
    outcome = export.finish()
    assert outcome.frames == 2 and (tmp_path / "points.ply").is_file()
    assert len(json.loads((tmp_path / "poses.json").read_text())["frames"]) == 2


def test_memory_of_the_whole_scene_exports_does_not_grow_with_the_stream(tmp_path, monkeypatch):
    """Peak traced allocations for 10 and 60 frames. The point caps are reached early; what may add up per frame is
    the cameras, the names and the returned list of files (about 2 KB per frame), never the frames' maps (32 KB per
    frame here, 4 MB at 518 x 392)."""
    import streamcache_vggt.exports.selection as selection

    monkeypatch.setattr(selection, "KEY_BATCH", 4096)  # percentile passes batch 4096 values, not a million
    base = _synthetic_reconstruction()

    def peak(num_frames: int) -> int:
        out = tmp_path / f"run_{num_frames}"
        options = {"ply": {"max_points": 2000}, "glb": {"max_points": 2000}}
        export = StreamingExport(out, formats="ply,glb,depth,poses", conf_threshold="50%", options=options)
        export.start()
        tracemalloc.start()
        for index in range(num_frames):
            result = next(pipeline_results(base))
            result.update(frame_index=index, name=f"frame_{index:06d}", timestamp=float(index))
            export.add_frame(result)
        outcome = export.finish()
        _, largest = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert outcome.failures == {} and outcome.frames == num_frames
        return largest

    small, large = peak(10), peak(60)
    per_frame = (large - small) / 50
    assert per_frame < 3000, (small, large, per_frame)


# ---------------------------------------------------------------------------------------------- failures, folders


def test_a_failing_format_does_not_stop_the_others(recon, tmp_path):
    intrinsics = recon.intrinsics.copy()
    intrinsics[1, 0, 0] = -3.0  # a degenerate predicted camera: the COLMAP model cannot hold it
    broken = dataclasses.replace(recon, intrinsics=intrinsics)
    _, outcome = stream_export(broken, tmp_path / "stream", formats=ALL_FORMATS, conf_threshold="50%")
    assert list(outcome.failures) == ["colmap"] and "frames [1]" in outcome.failures["colmap"]
    for name in ("points.ply", "scene.glb", "poses.json", "trajectory_tum.txt", "depth/depth.json"):
        assert (tmp_path / "stream" / name).is_file(), name
    assert not (tmp_path / "stream" / "colmap" / "sparse" / "0" / "cameras.txt").exists()

    with pytest.raises(ExportError) as error:
        export_reconstruction(broken, tmp_path / "memory", formats="colmap,ply,poses", conf_threshold="50%")
    assert list(error.value.failures) == ["colmap"] and "frames [1]" in str(error.value)
    assert {path.name for path in error.value.files} == {"points.ply", "poses.json", "trajectory_tum.txt"}
    assert (tmp_path / "memory" / "points.ply").is_file()


def test_a_per_frame_write_failure_stops_only_that_format(recon, tmp_path, monkeypatch):
    import streamcache_vggt.exports.frame_writers as frame_writers  # the depth format's per-frame writer

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(frame_writers, "write_depth_floats", disk_full)
    _, outcome = stream_export(recon, tmp_path, formats="depth,ply,poses", conf_threshold="50%")
    assert list(outcome.failures) == ["depth"] and "No space left on device" in outcome.failures["depth"]
    assert (tmp_path / "points.ply").is_file() and (tmp_path / "poses.json").is_file()
    assert not (tmp_path / "depth" / "depth.json").exists()


def test_bad_options_fail_before_any_frame(tmp_path):
    with pytest.raises(ValueError, match=r"Unknown option\(s\) \['max_pionts'\] for the ply export"):
        StreamingExport(tmp_path, formats="ply", options={"ply": {"max_pionts": 3}})
    with pytest.raises(ValueError, match="not exported"):
        StreamingExport(tmp_path, formats="ply", options={"glb": {}})
    assert list(tmp_path.iterdir()) == []


def test_output_folders_are_checked_without_leaving_anything(tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(ValueError, match=r"'.*file.txt' is an existing file; expected a folder"):
        check_output_dir(a_file)
    with pytest.raises(ValueError, match=r"cannot create output folder '.*file.txt/out'"):
        check_output_dir(a_file / "out")
    with pytest.raises(ValueError, match="cannot create output folder '/proc/streamcache_out'"):
        check_output_dir("/proc/streamcache_out")
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # only checked: created when the run starts


@pytest.mark.parametrize("writer", ["streamed", "in memory"])
def test_clean_removes_only_the_files_a_run_writes(recon, tmp_path, writer):
    if writer == "streamed":
        stream_export(recon, tmp_path, formats=ALL_FORMATS, conf_threshold="50%")
    else:
        export_reconstruction(recon, tmp_path, formats=ALL_FORMATS, conf_threshold="50%")
    # Files of someone else, also where the exports write and with the names they use.
    (tmp_path / "notes.txt").write_text("mine")
    np.save(tmp_path / "depth" / "ground_truth_0.npy", np.zeros(3))
    Image.new("L", (4, 4)).save(tmp_path / "depth" / "ground_truth_0.png")
    Image.new("L", (4, 4)).save(tmp_path / "colmap" / "images" / "extra.png")
    export = StreamingExport(tmp_path, formats="poses")
    expected = ["colmap", "depth", "points.ply", "poses.json", "scene.glb", "trajectory_tum.txt"]
    assert export.existing_outputs() == sorted(expected + (["frame_store"] if writer == "streamed" else []))
    deleted = export.clean()
    assert len(deleted) == len(set(deleted)) > 5 * recon.num_frames
    assert sorted(path.relative_to(tmp_path).as_posix() for path in tmp_path.rglob("*")) == [
        "colmap", "colmap/images", "colmap/images/extra.png",
        "depth", "depth/ground_truth_0.npy", "depth/ground_truth_0.png", "notes.txt",
    ]
    assert export.existing_outputs() == []


def test_json_documents_are_written_frame_by_frame_as_json_dumps_would(tmp_path):
    from streamcache_vggt.exports.json_lists import write_json_with_frames

    head = {"width": 56, "nested": {"a": [1, 2.5, None]}, "text": "é"}
    one = [{"index": 0, "matrix": [[1.0, 0.0], [0.0, 1.0]]}]
    cases = [[], one, [{"index": i, "x": [i, {"y": "z"}]} for i in (0, 1)]]
    for frames in cases:
        path = write_json_with_frames(tmp_path / "doc.json", head, iter(frames))
        assert path.read_text() == json.dumps({**head, "frames": frames}, indent=2)

    def failing():
        yield {"index": 0}
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_json_with_frames(tmp_path / "doc.json", head, failing())
    assert sorted(path.name for path in tmp_path.iterdir()) == ["doc.json"]  # the previous document, no leftovers


def test_the_point_selection_without_origin_is_the_same_points(recon):
    """PLY and GLB ask for no frame / pixel: the same points, colours and confidences, 24 bytes per point fewer."""
    full = recon.confident_points("35%", max_points=100)
    bare = recon.confident_points("35%", max_points=100, with_origin=False)
    assert set(bare) == {"points", "colors", "confidence"}
    for name in bare:
        np.testing.assert_array_equal(bare[name], full[name])


def test_frame_names_that_are_unsafe_or_collide_get_distinct_safe_file_names(recon, tmp_path):
    names = ["a\tb.png", "a\nb.png", "ab.png"]  # the first two only differ in a control character
    renamed = dataclasses.replace(recon, frame_names=names)
    export_reconstruction(renamed, tmp_path / "memory", formats="colmap,depth,poses", conf_threshold="35%")
    _, outcome = stream_export(renamed, tmp_path / "stream", formats="colmap,depth,poses", conf_threshold="35%")
    assert outcome.failures == {} and outcome.frames == 3
    for out in (tmp_path / "memory", tmp_path / "stream"):
        assert sorted(path.name for path in (out / "colmap" / "images").iterdir()) == ["a_b.png", "a_b_2.png", "ab.png"]
        assert {"a_b.npy", "a_b_2.npy", "ab.npy"} <= {path.name for path in (out / "depth").iterdir()}
        lines = [line for line in (out / "colmap" / "sparse" / "0" / "images.txt").read_text().splitlines()
                 if not line.startswith("#")]
        assert [line.split()[-1] for line in lines[::2]] == ["a_b.png", "a_b_2.png", "ab.png"]  # one line each
        assert [frame["name"] for frame in json.loads((out / "poses.json").read_text())["frames"]] == names
    memory, streamed = relative_files(tmp_path / "memory"), relative_files(tmp_path / "stream", exclude="frame_store/")
    assert streamed == memory
