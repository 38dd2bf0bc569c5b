"""Cache bytes side by side with the upstream code (issue 21): full and bounded caches, eager and static shapes.

For each setting the script streams a synthetic moving texture through a random-weight model (`throughput.py`'s
sizes, one thread, CPU) and prints what the cache holds at the last frame: ``cache.memory_bytes()`` (every
allocated slot's keys, values and metadata, global layers and camera caches), the bytes of the tokens actually
stored (keys and values only: what upstream's per-frame ``torch.cat`` holds, exactly), the allocated slots, the
reallocations (of the global layers' buffers; for the shared pool of an eager bounded cache, its repacks) and the
pool's detours (steps of one layer through a transient buffer, `cache_pool`). The upstream column quotes issue 21's
measurements of StreamVGGT (full cache) and OVGGT (bounded) on the same settings; ``--compare-src DIR`` adds the
same rows for another checkout's package (e.g. the commit before a change, exported with ``git archive``).

    OMP_NUM_THREADS=1 python benchmarks/cache_memory.py --compare-src /tmp/before/src
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch
from throughput import build_model, import_package_copy, moving_texture


@dataclass(frozen=True)
class Setting:
    label: str
    size: str
    resolution: tuple[int, int]  # width x height
    frames: int
    options: dict
    upstream_mb: float | None  # issue 21's measurement of the upstream code
    static: bool = False
    #: Options only this checkout knows (the issue-29 presets): not run for ``--compare-src``.
    new_options: bool = False


def preset_options(name: str, **arguments) -> dict:
    """The cache options of an upstream preset (`upstream_cache_config`), as `new_session` overrides."""
    from streamcache_vggt import StreamCacheConfig, upstream_cache_config

    values = upstream_cache_config(name, **arguments).to_dict()
    return {key: value for key, value in values.items() if key in StreamCacheConfig.option_names()}


BOUNDED = dict(compressor="hybrid", budget=2720)
SETTINGS = (
    Setting("full cache, tiny, frame 200", "tiny", (140, 112), 200, dict(compressor="none"), 38.1),
    Setting("full cache, mid (embed 384, depth 8, 196x252), frame 40", "mid", (252, 196), 40,
            dict(compressor="none"), 256.6),
    Setting("bounded, budget 2,720 (8 frames / layer), dynamic, eager", "tiny", (140, 112), 40,
            dict(BOUNDED, budget_allocation="dynamic"), 1.78),
    Setting("same, uniform, eager", "tiny", (140, 112), 40, dict(BOUNDED, budget_allocation="uniform"), 1.78),
    Setting("bounded, dynamic, static shapes (compile=True)", "tiny", (140, 112), 40,
            dict(BOUNDED, budget_allocation="dynamic"), 1.78, static=True),
    Setting("bounded, uniform, static shapes (compile=True)", "tiny", (140, 112), 40,
            dict(BOUNDED, budget_allocation="uniform"), 1.78, static=True),
    # Issue 29: the presets at the same budget (per-head storage, own buffers; camera caches as upstream: InfiniteVGGT
    # unbounded, OVGGT within its camera budget of 384 entries).
    Setting("infinitevggt preset, total_budget 2,720, eager", "tiny", (140, 112), 40,
            preset_options("infinitevggt", total_budget=2720), None, new_options=True),
    Setting("ovggt preset, total_budget 2,720, camera_budget 384, fixed-interval anchors, eager", "tiny", (140, 112),
            40, preset_options("ovggt", total_budget=2720, history_anchor_strategy="fixed_interval",
                               anchor_interval=10), None, new_options=True),
    Setting("window, budget 2,720, uniform, eager", "tiny", (140, 112), 40,
            dict(compressor="window", budget=2720, budget_allocation="uniform"), None, new_options=True),
)


def measure(package, setting: Setting, seed: int) -> dict:
    """Stream ``setting`` with ``package`` (this checkout's or another's); the cache's bytes after the last frame."""
    model = build_model(setting.size, torch.device("cpu"), seed, package=package)
    session = model.new_session(**setting.options)
    session.cache.static_shapes = setting.static  # what compile=True selects, without compiling
    width, height = setting.resolution
    start = time.process_time()
    with torch.no_grad():
        for output in model.stream(moving_texture(setting.frames, height, width), session=session):
            pass
    cache = output.cache
    pool = getattr(cache, "pool", None)
    camera = cache.camera
    # OVGGT's per-block camera caches (`PerLayerCameraCache`) have a storage per trunk block; the others one storage.
    layers = [*cache.layers, *(camera.layers if hasattr(camera, "block_reservation") else [camera.storage])]
    stored_kv = sum(
        layer.keys[:, :, : layer.length].numel() * 2 * layer.keys.element_size() for layer in layers if layer.capacity
    )
    return {
        "bytes": cache.memory_bytes(),
        "stored_kv": stored_kv,
        "slots": sum(cache.capacity_tokens()),
        "stored": sum(cache.stored_tokens()),
        # The global layers' shared pool (eager bounded, issue 21) counts its repacks and one-layer detours itself.
        "reallocations": pool.repacks if pool is not None else sum(getattr(layer, "reallocations", 0)
                                                                  for layer in cache.layers),
        "detours": pool.detours if pool is not None else "-",
        "cpu_s": time.process_time() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--compare-src", help="another checkout's src folder, measured on the same settings")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", help="comma-separated row numbers (1-based) to run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    import streamcache_vggt

    packages = [("ours", streamcache_vggt)]
    if args.compare_src:
        packages.append(("before", import_package_copy(args.compare_src)))
    rows = [s for i, s in enumerate(SETTINGS, 1) if not args.only or str(i) in args.only.split(",")]
    print("| setting | code | upstream MB (issue 21) | MB | / upstream | stored K/V MB | / stored | slots | stored "
          "tokens | reallocations | detours | CPU s |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for setting in rows:
        for name, package in packages:
            if setting.new_options and package is not streamcache_vggt:
                continue
            result = measure(package, setting, args.seed)
            mb, stored_mb = result["bytes"] / 1e6, result["stored_kv"] / 1e6
            upstream = setting.upstream_mb
            versus = f"{mb / upstream:.2f}" if upstream else "-"
            print(
                f"| {setting.label} | {name} | {upstream if upstream else '-'} | {mb:.2f} | {versus} | "
                f"{stored_mb:.2f} | {mb / stored_mb:.2f} | {result['slots']:,} | {result['stored']:,} | "
                f"{result['reallocations']} | {result['detours']} | {result['cpu_s']:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
