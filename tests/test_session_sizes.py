"""Sessions are data, checked before they allocate (issue 30 item 2) and read in one format (issue 28 item 4).

A session of the demo model (default budget 1,280: a shared pool of about 1,350 slots) is saved, then copies are
crafted the way an attacker would: a size in the metadata raised (the pool to 3,000,000 or 10^12 slots, a camera or a
layer capacity or reservation to 10^9, the budget to 10^12) and the checksum computed again, so that only the checks
behind it can refuse the file. Each must be refused with one line naming the field, before any buffer is made: the
loads run in a fresh process whose address space is capped a little above what the model already takes, so a
regression fails (or dies) instead of taking the machine's memory — and the cap is shown to refuse an allocation of
the claimed size, so the test cannot pass by the cap being loose.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import streamcache_vggt
from streamcache_vggt import StreamVGGTModel, StreamVGGTSession
from streamcache_vggt.session_checks import READABLE_SESSION_FORMATS, SESSION_FORMAT_VERSION, session_checksum

#: Address space the capped process may take beyond what the loaded model holds (the pool the file claims at
#: 3,000,000 slots needs several times more; a correct load reads a file of a few hundred KB).
HEADROOM_BYTES = 256 * 2**20


@pytest.fixture(scope="module")
def demo_model() -> StreamVGGTModel:
    return StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL).eval()


@pytest.fixture(scope="module")
def saved(demo_model, tmp_path_factory):
    """Twelve frames of the demo model with its defaults (bounded, eager: the shared pool), saved."""
    path = tmp_path_factory.mktemp("session") / "session.safetensors"
    frames = torch.rand(12, 1, 3, 70, 98, generator=torch.Generator().manual_seed(0))
    session = demo_model.new_session()
    with torch.no_grad():
        list(demo_model.stream(iter(frames), session=session))
    assert session.cache.pool is not None and session.cache.pool.capacity < 1400
    session.save(path)
    return path


def _metadata(path) -> dict:
    with safe_open(path, "pt") as handle:
        return json.loads(handle.metadata()["streamvggt_session"])


def _crafted(path, target, edit, sign: bool = True):
    """A copy of the session at ``path`` with its metadata changed by ``edit`` (and signed again)."""
    metadata, tensors = _metadata(path), load_file(path)
    edit(metadata)
    if sign:
        metadata["checksum"] = {"crc32": session_checksum(metadata, tensors)}
    save_file(tensors, target, metadata={"streamvggt_session": json.dumps(metadata)})
    return target


CRAFTED = {
    "pool capacity 3,000,000": (lambda m: m["cache"]["pool"].update(capacity=3_000_000),
                                "cache pool capacity is 3000000, more than the"),
    "pool capacity 10^12": (lambda m: m["cache"]["pool"].update(capacity=10**12),
                            "cache pool capacity is 1000000000000, more than the"),
    "camera capacity 10^9": (lambda m: m["cache"]["camera"].update(capacity=10**9),
                             "cache camera layer capacity is 1000000000, more than the"),
    "camera reservation 10^9": (lambda m: m["cache"]["camera"].update(capacity=10**9, reserve_tokens=10**9),
                                "cache camera layer reserve_tokens is 1000000000, more than the"),
    "layer capacity 10^9": (lambda m: m["cache"]["layers"][1].update(capacity=10**9),
                            "cache layer 1 capacity is 1000000000, more than the"),
    "layer reservation 10^9": (lambda m: m["cache"]["layers"][0].update(reserve_tokens=10**9),
                               "cache layer 0 reserve_tokens is 1000000000, more than the"),
    "budget 10^12": (lambda m: m["cache_config"].update(budget=10**12),
                     "but budget 1000000000000 reserves its largest layer budget"),
}

CAPPED_LOADS = textwrap.dedent(
    """
    import json, resource, sys
    import torch
    torch.set_num_threads(1)
    import streamcache_vggt
    from streamcache_vggt import StreamVGGTModel, StreamVGGTSession

    model = StreamVGGTModel.from_pretrained(streamcache_vggt.DEMO_MODEL).eval()
    session = model.load_session(sys.argv[2])  # the genuine file, before the cap: what a slot costs
    slot_bytes = session.cache.layers[0].bytes_per_slot()
    del session
    held = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize()
    resource.setrlimit(resource.RLIMIT_AS, (held + int(sys.argv[1]), resource.getrlimit(resource.RLIMIT_AS)[1]))
    results = {}
    for path in sys.argv[2:]:
        try:
            model.load_session(path)
            results[path] = "loaded"
        except ValueError as error:
            results[path] = str(error)
    try:  # the cap must refuse what the crafted pool claims, or the test above proves nothing
        torch.empty(3_000_000 * slot_bytes, dtype=torch.uint8).fill_(0)
        results["cap"] = "allocated"
    except (MemoryError, RuntimeError):
        results["cap"] = "refused"
    print(json.dumps(results))
    """
)


def test_crafted_sizes_are_refused_in_one_line_before_anything_is_allocated(saved, tmp_path):
    files = {name: _crafted(saved, tmp_path / f"crafted{i}.safetensors", edit)
             for i, (name, (edit, _)) in enumerate(CRAFTED.items())}
    completed = subprocess.run(
        [sys.executable, "-c", CAPPED_LOADS, str(HEADROOM_BYTES), str(saved), *map(str, files.values())],
        capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert completed.returncode == 0, completed.stderr[-2000:]
    results = json.loads(completed.stdout.strip().splitlines()[-1])
    assert results["cap"] == "refused"  # 3,000,000 slots do not fit under the cap: a regression would fail here
    assert results[str(saved)] == "loaded"  # the genuine file loads under the same cap
    for name, path in files.items():
        message = results[str(path)]
        assert str(path) in message and CRAFTED[name][1] in message, (name, message)
        assert "\n" not in message and "the session file is inconsistent" in message, name


def test_an_edit_that_keeps_the_old_checksum_is_refused_as_an_edit(demo_model, saved, tmp_path):
    """The checksum covers the metadata: a budget raised by hand is detected before any field is read."""
    edited = _crafted(saved, tmp_path / "edited.safetensors", lambda m: m["cache_config"].update(budget=10**12),
                      sign=False)
    with pytest.raises(ValueError, match="does not match the checksum saved with it; the file is corrupt or was"):
        demo_model.load_session(edited)


@pytest.mark.parametrize("found, named", [(1, "has format 1"), (None, "has no format version")])
def test_a_session_of_another_format_is_refused_naming_both_formats(demo_model, saved, tmp_path, found, named):
    def older(metadata):
        metadata.pop("format_version")
        if found is not None:
            metadata["format_version"] = found
    path = _crafted(saved, tmp_path / "older.safetensors", older)
    for read in (lambda: demo_model.load_session(path), lambda: StreamVGGTSession.saved_signature(path)):
        with pytest.raises(ValueError) as error:
            read()
        message = str(error.value)
        assert message == (f"{path}: the session file {named}; this version of streamcache-vggt reads session formats "
                           "2 and 3 (re-create the session by streaming again)")


def test_a_format_2_session_still_loads_and_resumes_as_written(demo_model, saved, tmp_path):
    """Format 3 added only the per-head identities (format 2 could not save per-head layers): a shared-selection
    file of format 2 is the same file with another version number, and resumes as the format-3 one does."""
    assert SESSION_FORMAT_VERSION == 3 and READABLE_SESSION_FORMATS == (2, 3)
    assert _metadata(saved)["format_version"] == 3
    older = _crafted(saved, tmp_path / "format2.safetensors", lambda m: m.update(format_version=2))
    frame = torch.rand(1, 3, 70, 98, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = next(demo_model.stream([frame], session=demo_model.load_session(saved)))
        resumed = next(demo_model.stream([frame], session=demo_model.load_session(older)))
    for name in ("pose_enc", "depth", "world_points"):
        assert torch.equal(getattr(resumed, name), getattr(expected, name)), name


def test_a_session_without_a_model_signature_is_refused(demo_model, saved, tmp_path):
    """No 'before signatures' path: a file without one (consistently signed) is refused, never loaded unchecked."""
    path = _crafted(saved, tmp_path / "unsigned.safetensors", lambda m: m.pop("model_signature"))
    with pytest.raises(ValueError, match="model signature"):
        demo_model.load_session(path)
