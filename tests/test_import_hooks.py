"""Cheap imports: `import streamcache_vggt` loads no pipeline / image-processing / eval code, yet registers everything.

The fresh-process check inspects ``sys.modules`` (it times nothing); the post-import hook is tested on two throw-away
modules in every import order (the in-process suite adds the real one: conftest imports the package before any test
module imports `transformers.pipelines`).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

import streamcache_vggt
from streamcache_vggt.hub.import_hooks import PostImportHooks

# Modules that `import streamcache_vggt` and `streamcache-vggt --help` must not load (prefixes).
HEAVY_PREFIXES = (
    "transformers.pipelines",
    "transformers.image_processing_utils",
    "transformers.image_processing_backends",
    "transformers.processing_utils",
    "transformers.models.auto.image_processing_auto",
    "streamcache_vggt.pipeline_streamvggt",
    "streamcache_vggt.image_processing_streamvggt",
    "streamcache_vggt.frame_sources",
    "streamcache_vggt.hub.conversion",
    "streamcache_vggt.eval",
    "streamcache_vggt.exports",
    "streamcache_vggt.exports.visualization",
    "av",
    "open3d",
    "pycolmap",
    "trimesh",
    "rerun",
)

CHECK_SCRIPT = textwrap.dedent(
    """
    import json, sys
    heavy = tuple(json.loads(sys.argv[1]))
    submodules = tuple(prefix + "." for prefix in heavy)
    def loaded():
        return sorted(m for m in sys.modules if m in heavy or m.startswith(submodules))
    report = {}
    import streamcache_vggt
    report["after_import"] = loaded()
    from transformers import AutoConfig, AutoModel
    report["auto_config"] = AutoConfig.for_model("streamvggt").__class__.__name__
    report["auto_model"] = AutoModel._model_mapping[streamcache_vggt.StreamVGGTConfig].__name__
    from streamcache_vggt.cli.main import build_parser
    build_parser().format_help()
    report["after_cli_help"] = loaded()
    # The pipeline module first: it imports transformers.pipelines itself, the registration waits for it.
    from streamcache_vggt.pipeline_streamvggt import StreamingReconstructionPipeline
    from transformers.pipelines import PIPELINE_REGISTRY
    task = PIPELINE_REGISTRY.supported_tasks.get("streaming-3d-reconstruction", {})
    report["pipeline_impl"] = task.get("impl") is StreamingReconstructionPipeline
    report["pipeline_registered_impl"] = hasattr(StreamingReconstructionPipeline, "_registered_impl")
    from transformers.models.auto.image_processing_auto import IMAGE_PROCESSOR_MAPPING
    processors = IMAGE_PROCESSOR_MAPPING[streamcache_vggt.StreamVGGTConfig]
    report["image_processor"] = processors["pil"] is streamcache_vggt.StreamVGGTImageProcessor
    report["pending"] = list(streamcache_vggt.POST_IMPORT_HOOKS.pending)
    print(json.dumps(report))
    """
)


def run_fresh(script: str, *args: str) -> dict:
    result = subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_import_loads_no_pipeline_image_processing_or_eval_modules_and_still_registers():
    report = run_fresh(CHECK_SCRIPT, json.dumps(HEAVY_PREFIXES))
    assert report["after_import"] == []
    assert report["after_cli_help"] == []
    assert report["auto_config"] == "StreamVGGTConfig" and report["auto_model"] == "StreamVGGTModel"
    assert report["pipeline_impl"] and report["pipeline_registered_impl"]
    assert report["image_processor"]
    assert report["pending"] == []


def test_lazy_exports_resolve_and_unknown_names_raise():
    for name in streamcache_vggt.__all__:
        assert getattr(streamcache_vggt, name) is not None, name
    assert set(streamcache_vggt.__all__) <= set(dir(streamcache_vggt))
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        streamcache_vggt.not_a_name  # noqa: B018


# --- the hook itself, on throw-away modules -----------------------------------------------------------------------


@pytest.fixture
def hook_modules(tmp_path, monkeypatch):
    """``hooktarget`` (a registry) and ``hookprovider`` (which imports the target at its top, like the pipeline)."""
    (tmp_path / "hooktarget.py").write_text("REGISTRY = []\n")
    (tmp_path / "hookprovider.py").write_text("import hooktarget\n\nclass Thing:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    hooks = PostImportHooks()
    registered: list[tuple[object, object]] = []

    def register(provider):
        target = sys.modules["hooktarget"]
        target.REGISTRY.append(provider.Thing)  # needs both modules complete
        registered.append((target, provider))

    yield hooks, registered, register
    if hooks in sys.meta_path:
        sys.meta_path.remove(hooks)
    for name in ("hooktarget", "hookprovider"):
        sys.modules.pop(name, None)


def test_hook_target_first_imports_the_provider_and_registers(hook_modules):
    hooks, registered, register = hook_modules
    hooks.when_imported("hooktarget", "hookprovider", register)
    assert registered == [] and "hookprovider" not in sys.modules
    import hooktarget

    assert hooktarget.REGISTRY == [sys.modules["hookprovider"].Thing]
    assert len(registered) == 1 and hooks.pending == []


def test_hook_provider_first_waits_for_the_provider_to_finish(hook_modules):
    hooks, registered, register = hook_modules
    hooks.when_imported("hooktarget", "hookprovider", register)
    import hookprovider  # imports the target while it is half-initialised

    assert sys.modules["hooktarget"].REGISTRY == [hookprovider.Thing]
    assert len(registered) == 1 and hooks.pending == []


def test_hook_runs_at_once_when_both_are_already_imported(hook_modules):
    hooks, registered, register = hook_modules
    import hookprovider

    hooks.when_imported("hooktarget", "hookprovider", register)
    assert sys.modules["hooktarget"].REGISTRY == [hookprovider.Thing] and len(registered) == 1


def test_hook_leaves_other_imports_alone(hook_modules, tmp_path):
    hooks, registered, register = hook_modules
    hooks.when_imported("hooktarget", "hookprovider", register)
    assert hooks.find_spec("json") is None
    (tmp_path / "hookbystander.py").write_text("VALUE = 3\n")
    import hookbystander

    assert hookbystander.VALUE == 3 and registered == [] and hooks.pending == [("hooktarget", "hookprovider")]
    sys.modules.pop("hookbystander")
