"""The runner's protocol: loader defaults as class attributes, shared frame-option names, the metric table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from streamcache_vggt import StreamVGGTConfig
from streamcache_vggt.eval import registry
from streamcache_vggt.eval.config import EvaluationConfig
from streamcache_vggt.eval.datasets import BonnDataset, SevenScenesDataset, TUMRGBDDataset
from streamcache_vggt.eval.protocol import build_dataset_for_run, evaluation_protocol
from streamcache_vggt.eval.scene_renderer import make_sequence
from streamcache_vggt.eval.sequence import score_sequence

MODEL_CONFIG = StreamVGGTConfig()  # img_size 518, patch 14


def loader_for(dataset: str, root: Path, **options):
    return build_dataset_for_run(EvaluationConfig(dataset=dataset, root=str(root), **options), MODEL_CONFIG)


@pytest.mark.parametrize(
    "dataset, metrics, crop_size, alignment, resolution",
    [
        ("7scenes", ["recon"], 224, "median", (518, 392)),
        ("nrgbd", ["recon"], 224, "median", (518, 392)),
        ("eth3d", ["recon"], None, "umeyama", (518, 350)),
        ("synthetic", ["recon", "depth", "pose"], None, "median", (518, 392)),
    ],
)
def test_reconstruction_defaults_come_from_the_loader(tmp_path, dataset, metrics, crop_size, alignment, resolution):
    config = EvaluationConfig(dataset=dataset, root=str(tmp_path))
    loader = build_dataset_for_run(config, MODEL_CONFIG)
    cls = registry.get_dataset_class(dataset)
    assert (cls.default_crop_size, cls.default_recon_alignment) == (crop_size, alignment)
    protocol = evaluation_protocol(config, loader)
    assert protocol["metrics"] == metrics
    assert protocol["crop_size"] == crop_size and protocol["recon_alignment"] == alignment
    assert loader.resolution == resolution  # width img_size, height from the class's default_aspect


def test_video_depth_and_pose_defaults(tmp_path):
    (tmp_path / "depth_selection" / "val_selection_cropped" / "groundtruth_depth_gathered").mkdir(parents=True)
    for dataset, metrics, max_depth in (("bonn", ["depth"], 70.0), ("kitti", ["depth"], None), ("tum", ["pose"], None)):
        config = EvaluationConfig(dataset=dataset, root=str(tmp_path))
        loader = build_dataset_for_run(config, MODEL_CONFIG)
        assert loader.resolution is None  # native size: the model-input resize (evaluation_protocol.md §3.1) handles it
        protocol = evaluation_protocol(config, loader)
        assert protocol["metrics"] == metrics and "crop_size" not in protocol
        if metrics == ["depth"]:
            assert protocol["max_depth"] == max_depth and protocol["post_clip_max"] is None
    # An explicit option wins over the class default.
    config = EvaluationConfig(dataset="eth3d", root=str(tmp_path), crop_size=100, recon_alignment="median")
    protocol = evaluation_protocol(config, build_dataset_for_run(config, MODEL_CONFIG))
    assert (protocol["crop_size"], protocol["recon_alignment"]) == (100, "median")


def test_run_frame_options_map_onto_the_shared_loader_names(tmp_path):
    seven = loader_for("7scenes", tmp_path, stride=2, frames=3)
    assert (seven.stride, seven.max_frames) == (2, 3) and isinstance(seven, SevenScenesDataset)
    assert seven.protocol()["stride"] == 2 and seven.protocol()["max_frames"] == 3
    tum = loader_for("tum", tmp_path, stride=1, frames=100)
    assert (tum.stride, tum.max_frames) == (1, 100) and isinstance(tum, TUMRGBDDataset)
    bonn = loader_for("bonn", tmp_path, frames=500)
    assert bonn.max_frames == 500 and bonn.start == 30 and isinstance(bonn, BonnDataset)
    with pytest.raises(ValueError, match="no frame stride option"):
        loader_for("bonn", tmp_path, stride=2)
    with pytest.raises(ValueError, match="set the same thing"):
        loader_for("tum", tmp_path, stride=2, dataset_options={"stride": 3})
    with pytest.raises(ValueError, match="dataset 'tum'.*bogus"):
        loader_for("tum", tmp_path, dataset_options={"bogus": 1})


def test_every_registered_loader_declares_its_frame_options():
    for name, cls in registry.DATASETS.items():
        assert set(cls.frame_options) <= {"stride", "max_frames"} and "max_frames" in cls.frame_options, name
        assert set(cls.default_metrics) <= set(registry.METRIC_GROUPS) and cls.default_metrics, name
    assert set(registry.METRIC_GROUPS) <= set(registry.METRICS)


def test_scoring_calls_the_metric_table_of_the_registry(monkeypatch):
    sequence = make_sequence(num_frames=3, height=12, width=16, seed=0)
    extrinsics = np.linalg.inv(sequence.cam2world)[:, :3, :]
    prediction = {"extrinsics": extrinsics, "depth": sequence.depths, "input_size": (12, 16)}
    calls = []

    def fake_pose_metric(pred_cam2world, gt_cam2world):
        calls.append((pred_cam2world, gt_cam2world))
        return {"ATE": 1.5}

    monkeypatch.setitem(registry.METRICS, "pose", fake_pose_metric)
    protocol = {"metrics": ["pose", "depth"], "depth_alignment": "scale", "max_depth": None, "post_clip_max": None}
    metrics = score_sequence(sequence, prediction, protocol)
    assert metrics["pose"] == {"ATE": 1.5} and len(calls) == 1
    np.testing.assert_allclose(calls[0][0], sequence.cam2world, atol=1e-9)  # extrinsics inverted to cam2world
    assert metrics["depth"]["Abs Rel"] == pytest.approx(0.0, abs=1e-6)  # the real video-depth metric: exact depth
    assert metrics["depth"]["resize_to_gt"] == "none"
