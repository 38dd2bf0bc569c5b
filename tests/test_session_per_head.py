"""Per-head sessions save and resume bit-identically (issue 29; session format 3).

A per-head layer (``head_selection="per_head"``: the infinitevggt preset, OVGGT's layer 0) keeps a different token
set in every head, so a session also saves each head's token identities (``global.<i>.head_identity``). The stream
is cut at frame ``CUT``, saved, loaded into a new session and continued: every output of every later frame, every
layer's and head's token identities, stored keys and values and budgets after every frame must equal the
uninterrupted stream's exactly (the same arithmetic on the same numbers: no tolerance).
"""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from test_upstream_presets import ovggt_arguments, policy_fixture

from streamcache_vggt import upstream_cache_config
from streamcache_vggt.cache_camera_per_layer import PerLayerCameraCache
from streamcache_vggt.cache_layer_per_head import PerHeadLayer
from streamcache_vggt.session_checks import HEAD_IDENTITY, SESSION_FORMAT_VERSION, session_checksum
from streamcache_vggt.upstream_presets import LIFTED_CAMERA_BUDGET

#: Frames streamed before the save (OVGGT's fixture registers a history anchor every 8 frames: one is registered
#: before the cut and one after, so the resumed prefix grows as the uninterrupted one does).
CUT = 11
#: The cut with the fixture's camera budget: after frame 16, where its camera blocks are first cut (to different
#: lengths), so the file holds blocks of different lengths.
CAMERA_CUT = 18


def _state(model, session, frames) -> list[dict]:
    """Stream ``frames`` ``[B, S, 3, H, W]`` one per call; per frame its outputs and the cache's state after it."""
    cache, states = session.cache, []
    with torch.no_grad():
        for index in range(frames.shape[1]):
            output = model(frames[:, index : index + 1], session=session)
            states.append({
                "outputs": {key: value for key, value in output.items() if key not in ("cache",)},
                "identities": [cache.token_identities(layer).clone() for layer in range(len(cache.layers))],
                "kv": [(layer.stored_keys().clone(), layer.stored_values().clone()) for layer in cache.layers],
                "budgets": list(cache.budgets.budgets),
                "camera": cache.camera.stored_tokens(),
                "camera_ids": _camera_identities(cache.camera),
            })
    return states


def _camera_identities(camera) -> list[torch.Tensor]:
    """Every camera block's entries per head (OVGGT's per-block caches; the uniform camera storage has none)."""
    if not isinstance(camera, PerLayerCameraCache):
        return []
    return [camera.token_identities(block) for block in range(camera.num_caches)]


def _assert_equal(resumed: object, uninterrupted: object, where: str) -> None:
    if isinstance(uninterrupted, torch.Tensor):
        assert isinstance(resumed, torch.Tensor) and torch.equal(resumed, uninterrupted), where
    elif isinstance(uninterrupted, (list, tuple)):
        assert len(resumed) == len(uninterrupted), where  # type: ignore[arg-type]
        for index, (mine, theirs) in enumerate(zip(resumed, uninterrupted)):  # type: ignore[call-overload]
            _assert_equal(mine, theirs, f"{where}[{index}]")
    elif isinstance(uninterrupted, dict):
        assert set(resumed) == set(uninterrupted), where  # type: ignore[arg-type]
        for key in uninterrupted:
            _assert_equal(resumed[key], uninterrupted[key], f"{where}.{key}")  # type: ignore[index]
    else:
        assert resumed == uninterrupted, where


def _presets() -> dict[str, tuple]:
    _, infinite_inputs, _ = policy_fixture("infinitevggt")
    ovggt_config, ovggt_inputs, _ = policy_fixture("ovggt")
    return {
        "infinitevggt": (upstream_cache_config("infinitevggt", total_budget=272), infinite_inputs["images"]),
        "ovggt": (
            upstream_cache_config("ovggt", **ovggt_arguments(ovggt_config, camera_budget=LIFTED_CAMERA_BUDGET)),
            ovggt_inputs["images"],
        ),
        # The fixture's camera budget: per-block camera caches of different lengths, cut and reordered.
        "ovggt camera": (upstream_cache_config("ovggt", **ovggt_arguments(ovggt_config)), ovggt_inputs["images"]),
    }


@pytest.fixture(scope="module")
def presets():
    return _presets()


@pytest.fixture(scope="module")
def per_head_file(tiny_model, presets, tmp_path_factory):
    """The infinitevggt preset's session after ``CUT`` frames, saved."""
    cache_config, images = presets["infinitevggt"]
    session = tiny_model.new_session(cache_config)
    _state(tiny_model, session, images[:, :CUT])
    path = tmp_path_factory.mktemp("per_head") / "session.safetensors"
    session.save(path)
    return path


@pytest.mark.parametrize("name", ["infinitevggt", "ovggt", "ovggt camera"])
def test_a_resumed_per_head_stream_is_the_uninterrupted_one(tiny_model, presets, single_thread, tmp_path, name):
    cache_config, images = presets[name]
    uninterrupted = _state(tiny_model, tiny_model.new_session(cache_config), images)
    session = tiny_model.new_session(cache_config)
    cut = CAMERA_CUT if name == "ovggt camera" else CUT
    before = _state(tiny_model, session, images[:, :cut])
    assert any(isinstance(layer, PerHeadLayer) for layer in session.cache.layers)
    heads_differ = [ids[0, 0].tolist() != ids[0, 1].tolist() for ids in before[-1]["identities"]]
    assert heads_differ[0]  # the heads of layer 0 hold different tokens at the cut: the case the format must carry
    path = tmp_path / "session.safetensors"
    session.save(path)
    resumed = tiny_model.load_session(path)
    assert resumed.cache_config.head_selection == "per_head"
    after = _state(tiny_model, resumed, images[:, cut:])
    assert len(before) + len(after) == images.shape[1]
    for index, (mine, theirs) in enumerate(zip(before + after, uninterrupted)):
        _assert_equal(mine, theirs, f"{name} frame {index}")
    # The outputs did move after the cut (the check above compares something the policy shapes).
    assert not torch.equal(after[-1]["outputs"]["depth"], after[0]["outputs"]["depth"])
    if name == "ovggt camera":  # the camera blocks had different lengths at the save, and changed after it
        assert len(set(before[-1]["camera"])) > 1 and after[-1]["camera"] != before[-1]["camera"]


def test_a_per_head_file_holds_each_heads_identities_in_format_3(tiny_model, per_head_file):
    with safe_open(per_head_file, "pt") as handle:
        metadata = json.loads(handle.metadata()["streamvggt_session"])
    tensors = load_file(per_head_file)
    assert metadata["format_version"] == SESSION_FORMAT_VERSION == 3
    for index in range(tiny_model.config.depth):
        identity, keys = tensors[f"global.{index}.{HEAD_IDENTITY}"], tensors[f"global.{index}.keys"]
        assert identity.dtype == torch.int64 and list(identity.shape) == list(keys.shape[:3])
        rows = tensors[f"global.{index}.meta.frame"] * 17 + tensors[f"global.{index}.meta.token"]
        assert torch.equal(identity[:, 0], rows.long())
    assert not torch.equal(tensors[f"global.0.{HEAD_IDENTITY}"][0, 0], tensors[f"global.0.{HEAD_IDENTITY}"][0, 1])


def _edited_tensors(path, target, edit):
    """A copy of ``path`` with its tensors changed by ``edit`` and the checksum computed again (a crafted file)."""
    with safe_open(path, "pt") as handle:
        metadata = json.loads(handle.metadata()["streamvggt_session"])
    tensors = load_file(path)
    edit(tensors)
    metadata["checksum"] = {"crc32": session_checksum(metadata, tensors)}
    save_file(tensors, target, metadata={"streamvggt_session": json.dumps(metadata)})
    return target


def _scrambled_head_zero(tensors):
    tensors[f"global.1.{HEAD_IDENTITY}"][0, 0] = tensors[f"global.1.{HEAD_IDENTITY}"][0, 0].flip(0)


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda t: t.pop(f"global.2.{HEAD_IDENTITY}"), "cache layer 2: global.2.head_identity is missing, expected "
                                                       "int64 of shape [1, 2, "),
        (lambda t: t.update({f"global.0.{HEAD_IDENTITY}": t[f"global.0.{HEAD_IDENTITY}"].int()}),
         "global.0.head_identity is torch.int32 of shape"),
        (lambda t: t[f"global.3.{HEAD_IDENTITY}"].__setitem__((0, 1, 0), 10**6),
         "global.3.head_identity holds identities outside [0, 187)"),
        (_scrambled_head_zero, "head 0 of global.1.head_identity is not the layer's stored tokens"),
    ],
    ids=["missing", "int32", "unseen token", "head 0 not the rows"],
)
def test_a_per_head_file_with_wrong_identities_is_refused(tiny_model, per_head_file, tmp_path, edit, fragment):
    path = _edited_tensors(per_head_file, tmp_path / "edited.safetensors", edit)
    with pytest.raises(ValueError) as error:
        tiny_model.load_session(path)
    message = str(error.value)
    assert str(path) in message and "the session file is inconsistent" in message and fragment in message, message
    assert "\n" not in message


def test_identities_in_a_shared_selection_file_are_refused(tiny_model, fixture_inputs, tmp_path):
    session = tiny_model.new_session(compressor="evict", budget=272)
    with torch.no_grad():
        list(tiny_model.stream([fixture_inputs["images"][:, i] for i in range(3)], session=session))
    session.save(tmp_path / "shared.safetensors")
    tensors = load_file(tmp_path / "shared.safetensors")
    assert not any(key.endswith(HEAD_IDENTITY) for key in tensors)  # shared selection: the format-2 layout

    def add(edited):
        edited[f"global.0.{HEAD_IDENTITY}"] = torch.zeros(1, 2, edited["global.0.keys"].shape[2], dtype=torch.long)

    path = _edited_tensors(tmp_path / "shared.safetensors", tmp_path / "edited.safetensors", add)
    with pytest.raises(ValueError, match="cache layer 0: the file holds global.0.head_identity, but the saved cache "
                                         "keeps no per-head selection"):
        tiny_model.load_session(path)


def test_a_camera_block_file_that_does_not_fit_is_refused(tiny_model, presets, tmp_path):
    """OVGGT's per-block camera caches (``camera.<block>``): a block reservation no stream makes and a block without
    its heads' identities are refused before anything is restored."""
    cache_config, images = presets["ovggt camera"]
    session = tiny_model.new_session(cache_config)
    _state(tiny_model, session, images[:, :CAMERA_CUT])
    saved = tmp_path / "camera.safetensors"
    session.save(saved)
    with safe_open(saved, "pt") as handle:
        metadata = json.loads(handle.metadata()["streamvggt_session"])
    tensors = load_file(saved)
    assert [tensors[f"camera.{block}.keys"].shape[2] for block in range(4)] == session.cache.camera.stored_tokens()
    metadata["cache"]["camera"]["blocks"][1]["reserve_tokens"] = 10**9
    metadata["checksum"] = {"crc32": session_checksum(metadata, tensors)}
    save_file(tensors, tmp_path / "reserve.safetensors", metadata={"streamvggt_session": json.dumps(metadata)})
    with pytest.raises(ValueError, match="cache camera block 1 reserve_tokens 1000000000 and min_budget 0 do not fit "
                                         "camera budget 256"):
        tiny_model.load_session(tmp_path / "reserve.safetensors")
    path = _edited_tensors(saved, tmp_path / "identity.safetensors", lambda t: t.pop(f"camera.2.{HEAD_IDENTITY}"))
    with pytest.raises(ValueError, match="cache camera block 2: camera.2.head_identity is missing"):
        tiny_model.load_session(path)
