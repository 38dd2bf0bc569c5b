"""A Hugging Face Space serving the web demo: ``app.py``, ``requirements.txt`` and ``README.md`` (Space metadata)."""

from __future__ import annotations

import os
from pathlib import Path

SPACE_APP_TEMPLATE = '''"""Hugging Face Space: the streamcache-vggt web demo for {model_id}.

Written by `streamcache_vggt.hub.export.write_space_app`.
"""

import os

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")

import torch  # noqa: E402

from streamcache_vggt import StreamVGGTModel  # noqa: E402
from streamcache_vggt.app import build_app  # noqa: E402
from streamcache_vggt.app.inputs import DEFAULT_MAX_UPLOAD_BYTES  # noqa: E402

MODEL = os.environ.get("STREAMCACHE_VGGT_MODEL", {model_id!r})
DEVICE = torch.accelerator.current_accelerator() if torch.accelerator.is_available() else torch.device("cpu")

model = StreamVGGTModel.from_pretrained(MODEL).to(DEVICE).eval()
demo = build_app(model, title={title!r})

if __name__ == "__main__":
    demo.queue().launch(max_file_size=DEFAULT_MAX_UPLOAD_BYTES)  # Gradio refuses larger uploads before storing them
'''


def write_space_app(
    out_dir: str | os.PathLike[str],
    model_id: str,
    *,
    title: str | None = None,
    requirement: str = "streamcache-vggt[app]",
    sdk_version: str | None = None,
    license: str | None = None,
) -> list[Path]:
    """Write a Hugging Face Space (Gradio SDK) that serves the web demo for ``model_id``.

    A Space is its own repository, apart from the model's: upload ``out_dir`` as a Space, and the model folder
    written by `export_for_hub` as a model repo named ``model_id``.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created): ``app.py``, ``requirements.txt`` and ``README.md`` (the Space's metadata).
    model_id : str
        Hub repo id (or local folder) of a model in this package's format; ``$STREAMCACHE_VGGT_MODEL`` overrides it
        when the Space runs.
    title : str, optional
        Page and Space title; default ``"StreamCacheVGGT demo"``.
    requirement : str
        The pip requirement that installs this package with its ``app`` extra (e.g. a ``git+https://...`` URL
        ending in ``#egg=streamcache-vggt[app]``), written to ``requirements.txt``.
    sdk_version : str, optional
        Gradio version the Space runs; default the installed one.
    license : str, optional
        Space licence metadata (e.g. ``"cc-by-nc-sa-4.0"`` for a StreamVGGT-derived model).

    Returns
    -------
    list of Path
        The three files.
    """
    if not model_id or not isinstance(model_id, str):
        raise ValueError(f"`model_id` must be a Hub repo id or a folder, got {model_id!r}.")
    if sdk_version is None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            sdk_version = version("gradio")
        except PackageNotFoundError:
            raise ValueError("Gradio is not installed: pass `sdk_version` (the Space's Gradio).") from None
    title = title or "StreamCacheVGGT demo"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    metadata = [f"title: {title}", "sdk: gradio", f"sdk_version: {sdk_version}", "app_file: app.py"]
    if license:
        metadata.append(f"license: {license}")
    if "/" in model_id and not Path(model_id).exists():
        metadata += ["models:", f"  - {model_id}"]
    readme = (
        "---\n" + "\n".join(metadata) + "\n---\n\n"
        f"# {title}\n\nStreaming 3D reconstruction with `{model_id}` under a bounded KV cache: upload a video, "
        "watch the point cloud, the cameras and the cache grow, download PLY / GLB / COLMAP / poses. Written by "
        "`streamcache_vggt.hub.export.write_space_app`.\n"
    )
    files = {
        "app.py": SPACE_APP_TEMPLATE.format(model_id=model_id, title=title),
        "requirements.txt": requirement + "\n",
        "README.md": readme,
    }
    for name, text in files.items():
        (out_dir / name).write_text(text, encoding="utf-8")
    return [out_dir / name for name in files]


__all__ = ["SPACE_APP_TEMPLATE", "write_space_app"]
