"""Output activations of the DPT and camera heads, by registry name (pure functions)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .registry import Registry

HEAD_ACTIVATIONS = Registry("head activation")


@HEAD_ACTIVATIONS.register("exp")
def exp_activation(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(x)


@HEAD_ACTIVATIONS.register("expp1")
def expp1_activation(x: torch.Tensor) -> torch.Tensor:
    """``1 + exp(x)``: confidences are >= 1."""
    return 1 + torch.exp(x)


@HEAD_ACTIVATIONS.register("inv_log")
def inverse_log_activation(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) * (exp(|x|) - 1)``: the point head's signed log-space coordinates."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


@HEAD_ACTIVATIONS.register("linear")
def linear_activation(x: torch.Tensor) -> torch.Tensor:
    return x


@HEAD_ACTIVATIONS.register("relu")
def relu_activation(x: torch.Tensor) -> torch.Tensor:
    return F.relu(x)


def activate_dense_head(
    output: torch.Tensor, activation: str, conf_activation: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a dense head output ``[N, D, H, W]`` into ``values [N, H, W, D-1]`` and ``conf [N, H, W]``."""
    channels_last = output.permute(0, 2, 3, 1)
    values = HEAD_ACTIVATIONS.get(activation)(channels_last[..., :-1])
    conf = HEAD_ACTIVATIONS.get(conf_activation)(channels_last[..., -1])
    return values, conf


def activate_pose(pose: torch.Tensor, trans_act: str = "linear", quat_act: str = "linear", fov_act: str = "relu"):
    """Activate a ``[..., 9]`` absT_quaR_FoV encoding per part (translation, quaternion, field of view)."""
    translation = HEAD_ACTIVATIONS.get(trans_act)(pose[..., :3])
    quaternion = HEAD_ACTIVATIONS.get(quat_act)(pose[..., 3:7])
    fov = HEAD_ACTIVATIONS.get(fov_act)(pose[..., 7:])
    return torch.cat([translation, quaternion, fov], dim=-1)


__all__ = ["HEAD_ACTIVATIONS", "activate_dense_head", "activate_pose"]
