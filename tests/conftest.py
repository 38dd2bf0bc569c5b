"""Shared test fixtures: the upstream parity data in tests/fixtures and tiny models built from it.

The parity fixtures are the backbone of the suite: when a file of tests/fixtures is missing, tests that need it
fail loudly (they never skip).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from streamcache_vggt import StreamVGGTConfig, StreamVGGTModel

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES_DIR = REPO_ROOT / "tests" / "fixtures"
PARITY_DIR = FIXTURES_DIR / "parity_tiny"

torch.use_deterministic_algorithms(True, warn_only=True)


def pytest_configure(config):
    """Under pytest-xdist (the README's test command runs one worker per core), each worker gets its share of the
    cores: torch's default of one intra-op thread per core in every worker would oversubscribe them, and busy-waiting
    OpenMP threads then make everything many times slower. A test's own subprocesses get the same share."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        threads = max(1, (os.cpu_count() or 1) // int(workers))
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)  # and the processes the tests start (fresh-process checks)


@pytest.fixture(scope="module")
def single_thread():
    """One intra-op thread for a module (restored afterwards): the fixture model's ops are tiny, so one thread is
    faster and steadier on a loaded machine, and float summation order matches the single-threaded reference."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def require_fixture(path: Path) -> Path:
    if not path.exists():
        pytest.fail(
            f"Required fixture {path} is missing. The parity data lives in the repository under tests/fixtures "
            "(tests never skip it).",
            pytrace=False,
        )
    return path


def tolerance(reference: torch.Tensor) -> float:
    """The fixture README's bound: max|mine - ref| <= 1e-4 * max(1, max|ref|)."""
    return 1e-4 * max(1.0, reference.abs().max().item())


def assert_matches_reference(mine: torch.Tensor, reference: torch.Tensor, name: str) -> None:
    assert tuple(mine.shape) == tuple(reference.shape), f"{name}: shape {tuple(mine.shape)} vs {tuple(reference.shape)}"
    diff = (mine.detach().float() - reference).abs().max().item()
    assert diff <= tolerance(reference), f"{name}: max abs diff {diff:.3e} > tolerance {tolerance(reference):.3e}"


def config_from_fixture(fixture_config: dict, **overrides) -> StreamVGGTConfig:
    """Translate the fixture's neutral config.json into a `StreamVGGTConfig`."""
    agg, embed, camera = fixture_config["aggregator"], fixture_config["patch_embed"], fixture_config["camera_head"]
    depth_head, track = fixture_config["depth_head"], fixture_config["track_head"]
    values = dict(
        img_size=agg["img_size"],
        patch_size=agg["patch_size"],
        embed_dim=agg["embed_dim"],
        depth=agg["depth"],
        num_heads=agg["num_heads"],
        mlp_ratio=agg["mlp_ratio"],
        num_register_tokens=agg["num_register_tokens"],
        qkv_bias=agg["qkv_bias"],
        proj_bias=agg["proj_bias"],
        ffn_bias=agg["ffn_bias"],
        qk_norm=agg["qk_norm"],
        qk_norm_eps=agg["qk_norm_eps"],
        rope_freq=agg["rope_freq"],
        layer_norm_eps=agg["norm_eps"],
        patch_embed_depth=embed["depth"],
        patch_embed_num_heads=embed["num_heads"],
        patch_embed_mlp_ratio=embed["mlp_ratio"],
        patch_embed_num_register_tokens=embed["num_register_tokens"],
        patch_embed_img_size=embed["img_size"],
        patch_embed_layer_norm_eps=embed["norm_eps"],
        camera_trunk_depth=camera["trunk_depth"],
        camera_num_heads=camera["num_heads"],
        camera_iterations=camera["iterations"],
        camera_mlp_ratio=camera["mlp_ratio"],
        dpt_features=depth_head["features"],
        dpt_out_channels=depth_head["out_channels"],
        dpt_intermediate_layer_idx=depth_head["intermediate_layer_idx"],
        track_features=track["features"],
        track_hidden_size=track["hidden_size"],
        track_corr_levels=track["corr_levels"],
        track_corr_radius=track["corr_radius"],
        track_iters=track["iters"],
    )
    values.update(overrides)
    return StreamVGGTConfig(**values)


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    return require_fixture(PARITY_DIR)


@pytest.fixture(scope="session")
def fixture_config(parity_dir) -> dict:
    return json.loads((parity_dir / "config.json").read_text())


@pytest.fixture(scope="session")
def tiny_config(fixture_config) -> StreamVGGTConfig:
    return config_from_fixture(fixture_config)


@pytest.fixture(scope="session")
def fixture_weights(parity_dir) -> dict[str, torch.Tensor]:
    return load_file(parity_dir / "weights.safetensors")


@pytest.fixture(scope="session")
def fixture_inputs(parity_dir) -> dict[str, torch.Tensor]:
    return load_file(parity_dir / "inputs.safetensors")


@pytest.fixture(scope="session")
def reference(parity_dir) -> dict[str, torch.Tensor]:
    return load_file(parity_dir / "expected.safetensors")


def load_tiny_model(config: StreamVGGTConfig, weights: dict[str, torch.Tensor]) -> StreamVGGTModel:
    from streamcache_vggt import convert_official_checkpoint

    return convert_official_checkpoint(weights, config=config, causal=config.causal)


@pytest.fixture(scope="session")
def tiny_model(tiny_config, fixture_weights) -> StreamVGGTModel:
    """The fixture model (official-layout weights, fp32, eval mode). Do not mutate it in tests."""
    return load_tiny_model(tiny_config, fixture_weights)


@pytest.fixture(scope="module")
def model_dir(tiny_model, tmp_path_factory) -> Path:
    """The fixture model saved as a model folder (what `--model` takes); a module may override it (the app's tests
    save a model with a fixed field of view)."""
    path = tmp_path_factory.mktemp("model")
    tiny_model.save_pretrained(path)
    return path
