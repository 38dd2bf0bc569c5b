"""Distributed helpers of the runner: the ``accelerate`` process state, and broadcast / gather of plain objects.

Single-process runs need no process group: the helpers short-cut to the identity there.
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from accelerate import PartialState

__all__ = ["broadcast", "gather", "process_state"]

logger = logging.getLogger(__name__)


def broadcast(value: Any, state: PartialState) -> Any:
    """``value`` of the main process, on every process."""
    if state.num_processes == 1:
        return value
    from accelerate.utils import broadcast_object_list

    return broadcast_object_list([value])[0]


def gather(value: Any, state: PartialState) -> list[Any]:
    """Every process's ``value``, in process order, on every process."""
    if state.num_processes == 1:
        return [value]
    from accelerate.utils import gather_object

    return gather_object([value])


def process_state(device: str | None = None) -> PartialState:
    """The accelerate process state; CPU processes form a gloo group when no accelerator is there to use.

    Parameters
    ----------
    device : str, optional
        The run's device option (``"cpu"`` forces a CPU group).
    """
    from accelerate import PartialState
    from accelerate.utils import parse_flag_from_env

    # `PartialState()` only builds a multi-CPU group when told to use the CPU; without it, CPU-only torchrun /
    # `accelerate launch --multi_gpu` workers would each believe they are the only process.
    use_cpu = (
        device == "cpu" or parse_flag_from_env("ACCELERATE_USE_CPU") or not torch.accelerator.is_available()
    )
    state = PartialState(cpu=use_cpu)
    if state.num_processes == 1 and os.environ.get("MASTER_ADDR") and "WORLD_SIZE" not in os.environ:
        # What `accelerate launch --cpu --num_processes N` does without an MPI launcher: it starts one process.
        logger.warning(
            "Running as a single process although a multi-process launch was requested. `accelerate launch --cpu` "
            "starts several processes only through mpirun; on a CPU-only machine use `accelerate launch "
            "--multi_gpu --num_processes N` (torchrun, gloo) instead."
        )
    return state
