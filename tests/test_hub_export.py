"""Hub export: a folder that a fresh process loads with ``trust_remote_code`` without the package installed."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import streamcache_vggt
from streamcache_vggt import StreamVGGTConfig, StreamVGGTImageProcessor, StreamVGGTModel
from streamcache_vggt.hub.export import check_hub_code, export_for_hub, hub_code_files

PACKAGE_PARENT = Path(streamcache_vggt.__file__).resolve().parents[1]  # the folder that makes it importable


@pytest.fixture(scope="module")
def images(fixture_inputs):
    return fixture_inputs["images"]


@pytest.fixture(scope="module")
def exported(tiny_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("hub") / "tiny-streamvggt"
    processor = StreamVGGTImageProcessor.from_model_config(tiny_model.config, mode="pad")
    files = export_for_hub(tiny_model, folder, processor, license="cc-by-nc-sa-4.0", base_model="lch01/StreamVGGT")
    return folder, files


def test_export_writes_code_weights_card_and_pipeline(exported, tiny_model):
    folder, files = exported
    names = {path.name for path in files}
    assert {"config.json", "model.safetensors", "preprocessor_config.json", "README.md"} <= names
    # Every module reachable from the registered classes was copied, and nothing in them breaks remote loading.
    assert set(hub_code_files()) <= names
    assert check_hub_code(folder) == []
    config = json.loads((folder / "config.json").read_text())
    assert config["auto_map"] == {
        "AutoConfig": "configuration_streamvggt.StreamVGGTConfig",
        "AutoModel": "modeling_streamvggt.StreamVGGTModel",
    }
    assert config["custom_pipelines"]["streaming-3d-reconstruction"] == {
        "impl": "pipeline_streamvggt.StreamingReconstructionPipeline",
        "pt": ["AutoModel"],
    }
    processor_config = json.loads((folder / "preprocessor_config.json").read_text())
    expected_map = {"AutoImageProcessor": "image_processing_streamvggt.StreamVGGTImageProcessor"}
    assert processor_config["auto_map"] == expected_map
    assert processor_config["mode"] == "pad"
    card = (folder / "README.md").read_text()
    assert card.startswith("---\n") and "license: cc-by-nc-sa-4.0" in card and "trust_remote_code=True" in card
    assert "torch" in card and "transformers" in card
    # The export leaves the classes and the model as they were.
    assert StreamVGGTModel._auto_class is None and StreamVGGTConfig._auto_class is None
    assert "custom_pipelines" not in tiny_model.config.__dict__


def test_the_exported_folder_carries_no_live_capture_code(exported):
    folder, files = exported
    modules = sorted(path for path in files if path.suffix == ".py")
    assert "frame_sources.py" in {path.name for path in modules}  # the pipeline still takes files and FrameSources
    assert [path.name for path in modules if path.name.startswith("live")] == []
    threaded = []
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            if any(name.split(".")[0] in {"threading", "_thread", "socket", "select"} for name in names):
                threaded.append(path.name)
    assert threaded == []


def test_check_hub_code_names_the_offending_import(tmp_path):
    (tmp_path / "modeling_x.py").write_text(
        "from .helpers import f\nfrom .exports.ply import write_ply\nimport streamcache_vggt\nfrom . import rope\n"
    )
    problems = "\n".join(check_hub_code(tmp_path))
    assert "modeling_x.py: imports .helpers, which is not in the exported folder" in problems
    assert "modeling_x.py:2: imports from a sub-package" in problems
    assert "modeling_x.py:3: imports the package by name" in problems
    assert "modeling_x.py:4: uses `from . import`" in problems


def test_fresh_process_without_the_package_reproduces_the_model(exported, tiny_model, images, tmp_path):
    folder, _ = exported
    save_file({"images": images.contiguous()}, tmp_path / "images.safetensors")
    script = textwrap.dedent(
        f"""
        import importlib.util, sys
        from pathlib import Path

        # Hide the package: drop the folder that the editable install puts on sys.path.
        hidden = Path({str(PACKAGE_PARENT)!r})
        sys.path[:] = [entry for entry in sys.path if not entry or Path(entry).resolve() != hidden]
        if importlib.util.find_spec("streamcache_vggt") is not None:
            raise SystemExit("streamcache_vggt is still importable")

        import torch
        from PIL import Image
        from safetensors.torch import load_file, save_file
        from transformers import AutoImageProcessor, AutoModel, pipeline

        torch.set_num_threads({torch.get_num_threads()})  # same reduction order as this test's process
        folder = {str(folder)!r}
        images = load_file("images.safetensors")["images"]
        model = AutoModel.from_pretrained(folder, trust_remote_code=True)
        assert type(model).__module__.startswith("transformers_modules."), type(model).__module__
        with torch.no_grad():
            batch = model(images)
        streamed = list(model.stream(images[0], compressor="none"))
        processor = AutoImageProcessor.from_pretrained(folder, trust_remote_code=True)
        frame = Image.fromarray((images[0, 0].permute(1, 2, 0) * 255).round().byte().numpy())
        pipe = pipeline("streaming-3d-reconstruction", model=folder, trust_remote_code=True)
        results = pipe(images[0], compressor="none")
        assert "streamcache_vggt" not in sys.modules
        save_file(
            {{
                "depth": batch.depth.contiguous(),
                "world_points": batch.world_points.contiguous(),
                "pose_enc": batch.pose_enc.contiguous(),
                "stream_depth": torch.cat([o.depth for o in streamed], dim=1).contiguous(),
                "processed": processor(images=[frame], return_tensors="pt")["pixel_values"].contiguous(),
                "pipe_depth": torch.stack([torch.from_numpy(r["depth"]) for r in results]).contiguous(),
            }},
            "out.safetensors",
            metadata={{"processor": type(processor).__name__, "pipeline": type(pipe).__name__}},
        )
        """
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_MODULES_CACHE": str(tmp_path / "modules")}
    env.pop("PYTHONPATH", None)
    completed = subprocess.run(
        [sys.executable, "-I", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == 0, completed.stderr[-3000:]

    from safetensors import safe_open

    with safe_open(tmp_path / "out.safetensors", framework="pt") as handle:
        metadata = handle.metadata()
    assert metadata == {"processor": "StreamVGGTImageProcessor", "pipeline": "StreamingReconstructionPipeline"}
    remote = load_file(tmp_path / "out.safetensors")
    with torch.no_grad():
        local = tiny_model(images)
    for name in ("depth", "world_points", "pose_enc"):
        assert torch.equal(remote[name], getattr(local, name)), name
    local_stream = torch.cat([o.depth for o in tiny_model.stream(images[0], compressor="none")], dim=1)
    assert torch.equal(remote["stream_depth"], local_stream)
    assert torch.equal(remote["pipe_depth"], local_stream[0, ..., 0])
    # The saved processor is the exported one (pad mode, 56 x 56 output for a 56 x 42 frame).
    assert tuple(remote["processed"].shape) == (1, 3, 56, 56)


def test_package_is_importable_here_but_not_in_an_isolated_clean_path(tmp_path):
    """The isolation used above really hides the package (guards the test itself)."""
    script = (
        "import importlib.util, sys; from pathlib import Path; "
        f"sys.path[:] = [e for e in sys.path if not e or Path(e).resolve() != Path({str(PACKAGE_PARENT)!r})]; "
        "import streamcache_vggt"
    )
    completed = subprocess.run([sys.executable, "-I", "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert completed.returncode != 0 and "No module named 'streamcache_vggt'" in completed.stderr
