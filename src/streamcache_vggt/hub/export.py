"""Export a model as a self-contained Hub folder: weights, config, processor, pipeline and their code (remote code).

A folder written by `export_for_hub` loads in a process that does not have this package installed::

    model = AutoModel.from_pretrained(folder, trust_remote_code=True)
    processor = AutoImageProcessor.from_pretrained(folder, trust_remote_code=True)
    pipe = pipeline("streaming-3d-reconstruction", model=folder, trust_remote_code=True)

transformers copies the files defining the registered classes and, recursively, every module they import as
``from .module import Name`` (``transformers.dynamic_module_utils.get_relative_import_files``). That is why the hub
core is one flat folder (``docs/api.md``, style guide). `check_hub_code` verifies a saved folder against that rule.

`write_space_app` writes a Hugging Face Space (``app.py`` + ``requirements.txt`` + ``README.md``) serving the web
demo (`streamcache_vggt.app.build_app`) for an exported model.

This module is not part of the hub core: it imports the package, and nothing in the core imports it.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

logger = logging.getLogger(__name__)

# The modules whose classes are registered for the Auto classes / the pipeline: the roots of the copied code.
HUB_ENTRY_MODULES = (
    "configuration_streamvggt.py",
    "modeling_streamvggt.py",
    "image_processing_streamvggt.py",
    "pipeline_streamvggt.py",
)
PACKAGE_DIR = Path(__file__).resolve().parents[1]  # the package: its top level is the hub core

# Imports that transformers does not follow (or cannot resolve) in copied code.
_PACKAGE_IMPORT = re.compile(r"^\s*(?:import|from)\s+streamcache_vggt\b", re.MULTILINE)
_NESTED_RELATIVE_IMPORT = re.compile(r"^\s*from\s+\.(?:\.|\w+\.)\S*\s+import", re.MULTILINE)
_BARE_RELATIVE_IMPORT = re.compile(r"^\s*from\s+\.\s+import", re.MULTILINE)


def hub_code_files(package_dir: str | os.PathLike[str] = PACKAGE_DIR) -> list[str]:
    """File names that remote code needs: the entry modules and everything they import relatively (recursively)."""
    from transformers.dynamic_module_utils import get_relative_import_files

    package_dir = Path(package_dir)
    files = set()
    for entry in HUB_ENTRY_MODULES:
        files.add(entry)
        files.update(Path(path).name for path in get_relative_import_files(str(package_dir / entry)))
    return sorted(files)


def check_hub_code(folder: str | os.PathLike[str]) -> list[str]:
    """Problems that would break loading ``folder`` with ``trust_remote_code`` (empty when it is fine).

    Checks that every relatively imported module of every ``.py`` file in the folder is present, and that no file
    imports the package by name (``import streamcache_vggt``), a sub-package (``from .sub.module import``) or uses
    ``from . import module`` (transformers does not follow those two).
    """
    from transformers.dynamic_module_utils import get_relative_imports

    folder = Path(folder)
    problems = []
    for path in sorted(folder.glob("*.py")):
        text = path.read_text(encoding="utf-8")
        for module in sorted(get_relative_imports(path)):
            if not (folder / f"{module}.py").is_file():
                problems.append(f"{path.name}: imports .{module}, which is not in the exported folder")
        for pattern, what in (
            (_PACKAGE_IMPORT, "imports the package by name"),
            (_NESTED_RELATIVE_IMPORT, "imports from a sub-package or parent package"),
            (_BARE_RELATIVE_IMPORT, "uses `from . import`, which remote code does not follow"),
        ):
            for match in pattern.finditer(text):
                line = text.count("\n", 0, match.start()) + 1
                problems.append(f"{path.name}:{line}: {what}: {match.group(0).strip()}")
    return problems


# Import names whose distribution on PyPI is called differently.
_DISTRIBUTION_NAMES = {"PIL": "pillow"}


def third_party_requirements(folder: str | os.PathLike[str]) -> list[str]:
    """Distributions imported by the exported code (what a remote-code user must have installed)."""
    import sys

    from transformers.dynamic_module_utils import get_imports

    names = set()
    for path in Path(folder).glob("*.py"):
        names.update(get_imports(path))
    third_party = names - set(sys.stdlib_module_names) - {"__future__", "streamcache_vggt"}
    return sorted(_DISTRIBUTION_NAMES.get(name, name) for name in third_party)


def export_for_hub(
    model,
    out_dir: str | os.PathLike[str],
    processor=None,
    *,
    model_card: str | None = None,
    license: str | None = None,
    base_model: str | None = None,
    max_shard_size: str | int = "5GB",
) -> list[Path]:
    """Save ``model`` with its remote code, image processor, pipeline and a model card.

    Parameters
    ----------
    model : StreamVGGTModel
        The model to export (left unchanged: the auto-class registration is undone afterwards).
    out_dir : str or Path
        Output folder (created).
    processor : StreamVGGTImageProcessor, optional
        Default: built from the model config (`StreamVGGTImageProcessor.from_model_config`).
    model_card : str, optional
        The README.md text; default: a generated card (`default_model_card`).
    license, base_model : str, optional
        Hub metadata of the generated card (e.g. ``"cc-by-nc-sa-4.0"``, ``"lch01/StreamVGGT"``).
    max_shard_size : str or int
        Passed to ``save_pretrained``.

    Returns
    -------
    list of Path
        The files in ``out_dir``.

    Raises
    ------
    ValueError
        If the saved code would not load without the package (see `check_hub_code`); the message lists the imports.
    """
    from ..configuration_streamvggt import StreamVGGTConfig
    from ..image_processing_streamvggt import StreamVGGTImageProcessor
    from ..modeling_streamvggt import StreamVGGTModel
    from ..pipeline_streamvggt import STREAMING_RECONSTRUCTION_TASK, StreamingReconstructionPipeline

    out_dir = Path(out_dir)
    if processor is None:
        processor = StreamVGGTImageProcessor.from_model_config(model.config)
    if not hasattr(StreamingReconstructionPipeline, "_registered_impl"):
        raise ValueError(
            f"The {STREAMING_RECONSTRUCTION_TASK!r} pipeline is not registered; import streamcache_vggt first."
        )

    registered = [(StreamVGGTConfig, None), (StreamVGGTModel, "AutoModel"), (type(processor), "AutoImageProcessor")]
    previous = [(cls, cls.__dict__.get("_auto_class")) for cls, _ in registered]
    had_custom_pipelines = "custom_pipelines" in model.config.__dict__
    previous_pipelines = getattr(model.config, "custom_pipelines", None)
    try:
        # register_for_auto_class makes save_pretrained copy the defining modules and write `auto_map`.
        StreamVGGTConfig.register_for_auto_class()
        StreamVGGTModel.register_for_auto_class("AutoModel")
        type(processor).register_for_auto_class("AutoImageProcessor")
        # The pipeline's save_pretrained adds `custom_pipelines` to the config and copies the pipeline module, so that
        # `pipeline(task, model=out_dir, trust_remote_code=True)` works without the import-time registration.
        pipe = StreamingReconstructionPipeline(model=model, image_processor=processor, device=model.device)
        pipe.save_pretrained(out_dir, max_shard_size=max_shard_size)
    finally:
        for cls, value in previous:
            setattr(cls, "_auto_class", value)
        if had_custom_pipelines:
            model.config.custom_pipelines = previous_pipelines
        elif "custom_pipelines" in model.config.__dict__:
            del model.config.custom_pipelines

    missing = sorted(set(hub_code_files()) - {path.name for path in out_dir.glob("*.py")})
    problems = [f"{name} was not copied" for name in missing] + check_hub_code(out_dir)
    if problems:
        raise ValueError(
            f"The exported folder {out_dir} would not load with trust_remote_code: " + "; ".join(problems) + ". Hub "
            "code must import its modules as `from .module import Name` from the package's top folder."
        )
    text = model_card if model_card is not None else default_model_card(
        model.config, requirements=third_party_requirements(out_dir), license=license, base_model=base_model
    )
    (out_dir / "README.md").write_text(text, encoding="utf-8")
    logger.info(f"Exported {type(model).__name__} with remote code to {out_dir}")
    return sorted(path for path in out_dir.iterdir() if path.is_file())


def default_model_card(
    config, requirements: list[str], license: str | None = None, base_model: str | None = None
) -> str:
    """A model card for an exported model: metadata, usage with and without the package, configuration summary."""
    metadata = ["library_name: transformers", "tags:", "  - 3d-reconstruction", "  - vggt", "  - streaming"]
    metadata.append("  - custom_code")
    if license:
        metadata.append(f"license: {license}")
    if base_model:
        metadata.append(f"base_model: {base_model}")
    cache = config.cache_config
    return f"""---
{chr(10).join(metadata)}
---

# {"StreamVGGT" if config.causal else "VGGT"} for streaming 3D reconstruction (`streamcache_vggt` format)

A (Stream)VGGT model in the `streamcache_vggt` format: per frame it predicts the camera (extrinsics and
intrinsics), a depth map and a world point map with confidences, streaming frames through a bounded KV cache.
{"Converted from `" + base_model + "`." if base_model else ""}

## Usage without installing `streamcache_vggt` (remote code)

Needs `{", ".join(requirements)}`.

```python
import torch
from transformers import AutoImageProcessor, AutoModel, pipeline

model = AutoModel.from_pretrained("<this folder or repo>", trust_remote_code=True)
processor = AutoImageProcessor.from_pretrained("<this folder or repo>", trust_remote_code=True)
pixel_values = processor(images=frames, return_tensors="pt")["pixel_values"]  # [S, 3, H, W] in [0, 1]
for output in model.stream(pixel_values, compressor="none"):
    output.depth, output.world_points, output.extrinsics, output.intrinsics

pipe = pipeline("streaming-3d-reconstruction", model="<this folder or repo>", trust_remote_code=True)
for result in pipe(iter(frames)):
    result["depth"], result["world_points"], result["extrinsics"]
```

## Usage with the package

With `streamcache-vggt` installed (`pip install -e .` in its repository):

```bash
streamcache-vggt reconstruct video.mp4 --model <this folder or repo> --out out/ --export ply,poses
```

## Configuration

| field | value |
|---|---|
| image size / patch size | {config.img_size} / {config.patch_size} |
| aggregator depth / width / heads | {config.depth} / {config.embed_dim} / {config.num_heads} |
| default attention | {"frame-causal (StreamVGGT)" if config.causal else "bidirectional (VGGT)"} |
| default cache compressor / budget | {cache.compressor} / {cache.budget} tokens |

## Licence

{licence_text(license, base_model)}
"""


def licence_text(license: str | None, base_model: str | None) -> str:
    """The card's licence section, agreeing with its metadata: the ``license`` given is the weights' licence."""
    source = f" They come from `{base_model}`; its licence must allow that one." if base_model else ""
    if license:
        return f"The weights are released under `{license}` (this card's `license`).{source} The code is Apache-2.0."
    return (
        "The weights keep the licence of the checkpoint they come from (VGGT License v1 for VGGT-1B, non-commercial; "
        "VGGT-1B-Commercial's licence for that checkpoint; CC BY-NC-SA 4.0 for StreamVGGT; the package's demo model "
        "is Apache-2.0, see its model card). The code is Apache-2.0."
    )


def write_space_app(out_dir: str | os.PathLike[str], model_id: str, **options) -> list[Path]:
    """Write a Hugging Face Space (``app.py``, ``requirements.txt``, ``README.md``) serving the web demo for
    ``model_id`` (a model exported with `export_for_hub`); see `streamcache_vggt.app.space.write_space_app` for the
    options (``title``, ``requirement``, ``sdk_version``, ``license``).
    """
    from ..app.space import write_space_app as write

    return write(out_dir, model_id, **options)


__all__ = [
    "check_hub_code",
    "default_model_card",
    "export_for_hub",
    "hub_code_files",
    "third_party_requirements",
    "write_space_app",
]
