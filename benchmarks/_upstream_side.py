"""The upstream side of `upstream_parity.py`: the upstream code imported from a checkout, the tiny model built from
its classes, and a read-only recorder of its run (outputs, budgets, kept identities, boundary ties per frame)."""

from __future__ import annotations

import argparse
import importlib
import sys
import types
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import torch

OUTPUTS = {  # ours -> upstream's `inference` result key
    "pose_enc": "camera_pose",
    "depth": "depth",
    "depth_conf": "depth_conf",
    "world_points": "pts3d_in_other_view",
    "world_points_conf": "conf",
}
PACKAGES = {"ovggt": "ovggt", "infinitevggt": "streamvggt"}  # upstream name -> its Python package under src/

# --- upstream side -------------------------------------------------------------------------------------------------


def import_upstream(name: str, source: Path) -> types.SimpleNamespace:
    package = PACKAGES[name]
    root = source / "src"
    if not (root / package).is_dir():
        raise SystemExit(f"--upstream-src {source}: no {root / package}; expected a checkout of the upstream code")
    try:
        importlib.import_module("einops")
    except ImportError:  # only the track head's tracker imports it; no run here tracks
        sys.modules["einops"] = types.ModuleType("einops")
        sys.modules["einops"].rearrange = sys.modules["einops"].repeat = None  # type: ignore[attr-defined]
    sys.path.insert(0, str(root))
    modules = {
        key: importlib.import_module(f"{package}.{path}")
        for key, path in {
            "aggregator": "models.aggregator",
            "top": f"models.{package}",
            "camera": "heads.camera_head",
            "dpt": "heads.dpt_head",
            "track": "heads.track_head",
            "vit": "layers.vision_transformer",
            "layers": "layers",
        }.items()
    }
    return types.SimpleNamespace(**modules)


def build_upstream(name: str, up: types.SimpleNamespace, cfg: dict, args: argparse.Namespace) -> torch.nn.Module:
    """The tiny model module by module, as the fixture READMEs describe (the top-level constructors hard-code the
    ViT-L backbone): the upstream classes with the parity_tiny sizes."""
    agg, embed, camera, dpt, track = (
        cfg[k] for k in ("aggregator", "patch_embed", "camera_head", "depth_head", "track_head")
    )
    policy = (
        {
            "eviction_strategy": args.eviction_strategy,
            "intra_frame_keep_ratio": args.intra_frame_keep_ratio,
            "spatial_alpha": args.spatial_alpha,
        }
        if name == "ovggt"
        else {}
    )
    aggregator = up.aggregator.Aggregator(
        img_size=agg["img_size"],
        patch_size=agg["patch_size"],
        embed_dim=agg["embed_dim"],
        depth=agg["depth"],
        num_heads=agg["num_heads"],
        mlp_ratio=agg["mlp_ratio"],
        num_register_tokens=agg["num_register_tokens"],
        qkv_bias=True,
        proj_bias=True,
        ffn_bias=True,
        patch_embed="conv",
        aa_order=["frame", "global"],
        aa_block_size=1,
        qk_norm=True,
        rope_freq=agg["rope_freq"],
        init_values=0.01,
        **policy,
    )
    aggregator.patch_embed = up.vit.DinoVisionTransformer(
        img_size=embed["img_size"],
        patch_size=embed["patch_size"],
        embed_dim=embed["embed_dim"],
        depth=embed["depth"],
        num_heads=embed["num_heads"],
        mlp_ratio=embed["mlp_ratio"],
        block_fn=partial(up.layers.NestedTensorBlock, attn_class=up.layers.MemEffAttention),
        num_register_tokens=embed["num_register_tokens"],
        interpolate_antialias=True,
        interpolate_offset=0.0,
        block_chunks=0,
        init_values=1.0,
    )
    camera_kwargs = {"total_budget": args.camera_budget} if name == "ovggt" else {}
    dpt_kwargs = dict(
        dim_in=dpt["dim_in"],
        patch_size=dpt["patch_size"],
        features=dpt["features"],
        out_channels=dpt["out_channels"],
        intermediate_layer_idx=dpt["intermediate_layer_idx"],
    )
    track_head = up.track.TrackHead(
        dim_in=track["dim_in"],
        patch_size=track["patch_size"],
        features=track["features"],
        iters=track["iters"],
        stride=track["stride"],
        corr_levels=track["corr_levels"],
        corr_radius=track["corr_radius"],
        hidden_size=track["hidden_size"],
    )
    track_head.feature_extractor = up.dpt.DPTHead(**dpt_kwargs, feature_only=True, down_ratio=2, pos_embed=False)
    top_class = up.top.OVGGT if name == "ovggt" else up.top.StreamVGGT
    model = top_class.__new__(top_class)
    torch.nn.Module.__init__(model)
    model.aggregator = aggregator
    model.camera_head = up.camera.CameraHead(
        dim_in=camera["dim_in"],
        trunk_depth=camera["trunk_depth"],
        num_heads=camera["num_heads"],
        mlp_ratio=camera["mlp_ratio"],
        init_values=0.01,
        **camera_kwargs,
    )
    model.point_head = up.dpt.DPTHead(**dpt_kwargs, output_dim=4, activation="inv_log", conf_activation="expp1")
    model.depth_head = up.dpt.DPTHead(**dpt_kwargs, output_dim=2, activation="exp", conf_activation="expp1")
    model.track_head = track_head
    model.total_budget = args.total_budget  # what both `__init__`s set (`ovggt.py:35-51`, `streamvggt.py:22-27`)
    if name == "ovggt":
        model.eviction_strategy = args.eviction_strategy
        model.importance_weight = args.importance_weight
        model.intra_frame_keep_ratio = args.intra_frame_keep_ratio
        model.spatial_alpha = args.spatial_alpha
    return model


def _record_after(owner: Any, name: str, record: Callable[[Any], None]) -> None:
    """Replace ``owner.name`` by a call of the original that hands its result to ``record`` before returning it."""
    original = getattr(owner, name)

    def recorded(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        record(out)
        return out

    setattr(owner, name, recorded)


def _listed(budgets: torch.Tensor | None) -> list | None:
    return None if budgets is None else budgets.tolist()


class UpstreamRecorder:
    """Read-only instrumentation of an upstream run: the wrappers call the original and copy its results.

    Token identities come from exact matching of cached value rows to the value rows each frame produced (the
    ``qkv`` Linear's output, which the caches store unchanged); every row must match exactly one produced row.
    ``torch.topk`` is wrapped to find exact score ties at the keep/evict boundary, per frame and per module.
    """

    def __init__(self, model: torch.nn.Module, tokens_per_frame: int, iterations: int):
        self.model, self.tokens_per_frame, self.iterations = model, tokens_per_frame, iterations
        self.frame = 0
        self.global_rows: dict[tuple[int, int], dict[bytes, int]] = {}
        self.camera_rows: dict[tuple[int, int], dict[bytes, int]] = {}
        self.camera_calls: dict[int, int] = {}
        self.global_kv = None
        self.camera_kv = None
        self.global_budgets: list | None = None
        self.camera_budgets: list | None = None
        self.in_camera = False
        self.ties = {"global": set(), "camera": set()}
        self.frames: list[dict] = []
        self.anchor_frames: list[int] = []  # history anchors registered (upstream's `register_anchor` calls)
        self.crash: str | None = None  # upstream's own exception, if it raised (the frames before it are compared)
        self._install()

    def _install(self) -> None:
        agg, cam = self.model.aggregator, self.model.camera_head
        for layer, block in enumerate(agg.global_blocks):
            block.attn.qkv.register_forward_hook(partial(self._global_values, layer))
        for layer, block in enumerate(cam.trunk):
            block.attn.qkv.register_forward_hook(partial(self._camera_values, layer))
        forward = agg.forward

        def aggregator_forward(*a, **k):
            self.frame = k.get("past_frame_idx", self.frame)
            self.camera_calls = {}
            out = forward(*a, **k)
            self.global_kv = out[2]
            return out

        agg.forward = aggregator_forward
        _record_after(agg, "_calculate_dynamic_budgets", lambda out: setattr(self, "global_budgets", _listed(out)))
        camera_forward = cam.forward

        def camera_head_forward(*a, **k):
            self.in_camera = True
            try:
                out = camera_forward(*a, **k)
            finally:
                self.in_camera = False
            self.camera_kv = out[1]
            return out

        cam.forward = camera_head_forward
        if hasattr(cam, "_calculate_dynamic_budgets"):
            _record_after(cam, "_calculate_dynamic_budgets", lambda out: setattr(self, "camera_budgets", _listed(out)))
        if hasattr(cam, "sync_anchor_change"):
            _record_after(cam, "sync_anchor_change", lambda out: setattr(self, "camera_kv", out))

    def _rows(self, qkv_out: torch.Tensor, heads: int) -> torch.Tensor:
        batch, tokens, width = qkv_out.shape
        return qkv_out.reshape(batch, tokens, 3, heads, width // (3 * heads))[0, :, 2]  # values [N, heads, hd]

    def _global_values(self, layer, module, inputs, output) -> None:
        values = self._rows(output, self.model.aggregator.global_blocks[layer].attn.num_heads)
        for head in range(values.shape[1]):
            table = self.global_rows.setdefault((layer, head), {})
            for token in range(values.shape[0]):
                table[values[token, head].numpy().tobytes()] = self.frame * self.tokens_per_frame + token

    def _camera_values(self, layer, module, inputs, output) -> None:
        iteration = self.camera_calls.get(layer, 0)
        self.camera_calls[layer] = iteration + 1
        values = self._rows(output, self.model.camera_head.trunk[layer].attn.num_heads)
        for head in range(values.shape[1]):
            table = self.camera_rows.setdefault((layer, head), {})
            table[values[0, head].numpy().tobytes()] = self.frame * self.iterations + iteration

    @staticmethod
    def identities(kv, tables) -> list[torch.Tensor]:
        out = []
        for layer, entry in enumerate(kv):
            values = entry[1][0]  # [heads, N, hd]
            ids = [
                [tables[(layer, head)][row.numpy().tobytes()] for row in values[head]]
                for head in range(values.shape[0])
            ]
            out.append(torch.tensor(ids, dtype=torch.long))
        return out

    def topk(self, original, input, k, dim=-1, largest=True, sorted=True, **kwargs):
        size = input.shape[dim]
        if k < size:
            ordered = input.sort(dim=dim, descending=largest).values
            if bool((ordered.select(dim, k - 1) == ordered.select(dim, k)).any()):
                self.ties["camera" if self.in_camera else "global"].add(self.frame)
        return original(input, k, dim=dim, largest=largest, sorted=sorted, **kwargs)

    def frame_writer(self, index: int, frame: dict, result: dict) -> None:
        self.frames.append(
            {
                "outputs": {key: result[key].clone() for key in OUTPUTS.values()},
                "global_ids": self.identities(self.global_kv, self.global_rows),
                "camera_ids": self.identities(self.camera_kv, self.camera_rows),
                "global_budgets": self.global_budgets,
                "camera_budgets": self.camera_budgets,
            }
        )


def run_upstream(args, cfg, weights, images) -> UpstreamRecorder:
    up = import_upstream(args.upstream, args.upstream_src)
    model = build_upstream(args.upstream, up, cfg, args)
    model.load_state_dict(weights, strict=True)
    model.eval()
    recorder = UpstreamRecorder(model, cfg["inputs"]["tokens_per_frame"], cfg["camera_head"]["iterations"])
    frames = [{"img": images[0, index : index + 1]} for index in range(images.shape[1])]
    kwargs = {}
    if args.upstream == "ovggt":
        kwargs = {
            key: getattr(args, key)
            for key in (
                "history_anchor_strategy",
                "anchor_interval",
                "max_anchors",
                "coverage_threshold",
                "anchor_keep_ratio",
            )
        }
    original = torch.topk
    torch.topk = partial(recorder.topk, original)
    manager = getattr(sys.modules.get(f"{PACKAGES[args.upstream]}.utils.history_anchor"), "HistoryAnchorManager", None)
    register = getattr(manager, "register_anchor", None)
    if register is not None:

        def register_anchor(self, frame_idx):
            recorder.anchor_frames.append(frame_idx)
            return register(self, frame_idx)

        manager.register_anchor = register_anchor
    try:
        torch.manual_seed(args.rng_seed)
        with torch.no_grad():
            try:
                model.inference(frames, frame_writer=recorder.frame_writer, cache_results=False, **kwargs)
            except RuntimeError as error:  # e.g. its negative split once a prefix outgrows a shrunken cache
                recorder.crash = f"frame {len(recorder.frames)}: {error}"
    finally:
        torch.topk = original
        if register is not None:
            manager.register_anchor = register
    return recorder
