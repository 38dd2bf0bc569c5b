"""Benchmark runner: stream every sequence of a dataset through the model, score it, write JSON and a Markdown table.

:func:`run_evaluation` is the whole ``streamcache-vggt eval`` command as a function. Its steps live in one module
each:

1. :mod:`.config` -- :class:`EvaluationConfig`, the run;
2. :mod:`.protocol` -- the dataset loader (the loader classes hold their protocol defaults) and every option
   resolved against them, plus the run's signature;
3. :mod:`.results` -- the sequences whose results are already in ``out_dir`` are skipped (resume, after checking
   their signature); records, ``results.json``;
4. :mod:`.distributed` -- the remaining sequences are sharded across the processes of the ``accelerate`` state by
   index (``pending[rank::world_size]``, deterministic) and gathered on the main process after every round;
5. :mod:`.sequence` -- per sequence: stream the frames one at a time through ``model.stream`` (peak cache memory,
   FPS), then compute the protocol's metric groups (functions from :mod:`.registry`): 3D reconstruction
   (``recon``), video depth (``depth``) and camera pose (``pose``);
6. :mod:`.report` -- dataset means and ``results.md`` (per-sequence rows, a mean row, peak cache memory and FPS).

The runner is device-agnostic: the model runs on the ``accelerate`` state's device (or ``EvaluationConfig.device``).
The protocol it follows is described in ``docs/evaluation.md`` ("Running the benchmarks").
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..hub.loading import load_model, resolve_device, resolve_dtype
from ..hub.policy_choices import model_budget
from .config import EvaluationConfig
from .datasets.base import BaseSequenceDataset
from .distributed import broadcast, gather, process_state
from .protocol import build_dataset_for_run, evaluation_protocol, run_signature
from .report import format_markdown_table, report_notes, summarize
from .results import TABLE_FILE, load_finished, read_records, sequence_path, write_json, write_summary
from .sequence import evaluate_sequence

if TYPE_CHECKING:
    from accelerate import PartialState

    from ..modeling_streamvggt import StreamVGGTModel

__all__ = ["EvaluationConfig", "EvaluationResult", "run_evaluation"]

logger = logging.getLogger(__name__)


@dataclass
class EvaluationResult:
    """What :func:`run_evaluation` returns (complete on the main process; other ranks get their own share only).

    Attributes
    ----------
    records : list[dict]
        Per-sequence records in protocol order (main process: all finished sequences, including resumed ones).
    mean : dict
        Dataset scores per metric group (protocol aggregation).
    evaluated, skipped : list[str]
        Sequences evaluated in this run / taken from ``out_dir``.
    failed : dict[str, str]
        Sequence -> error message for sequences that raised (not written; a rerun retries them).
    table : str
        The Markdown table (main process).
    out_dir : Path
        Output folder.
    """

    records: list[dict[str, Any]]
    mean: dict[str, dict[str, float]]
    evaluated: list[str]
    skipped: list[str]
    failed: dict[str, str]
    table: str
    out_dir: Path


def run_evaluation(
    config: EvaluationConfig,
    model: StreamVGGTModel | None = None,
    state: PartialState | None = None,
) -> EvaluationResult:
    """Run a benchmark: evaluate the pending sequences of ``config.dataset`` and write the result files.

    Under ``accelerate launch`` every process must call this with the same ``config``; sequences are sharded by
    index and the main process writes all outputs.

    Parameters
    ----------
    config : EvaluationConfig
        The run (dataset, protocol options, model, cache settings, output folder).
    model : StreamVGGTModel, optional
        An already loaded model (moved to the run's device); default: `streamcache_vggt.hub.loading.load_model` on
        ``config.model``.
    state : accelerate.PartialState, optional
        The process state (default: ``PartialState()``, which also initialises the process group under
        ``accelerate launch``).

    Returns
    -------
    EvaluationResult
        On the main process: every finished record, the dataset mean and the table. On the other processes:
        only the records they evaluated.

    Raises
    ------
    ValueError
        For an invalid configuration, an empty dataset, or results of other settings in ``out_dir``.
    """
    state = process_state(config.device) if state is None else state
    device = _run_device(config, state)
    model = _prepare_model(config, model, device)
    model_id = config.model or getattr(model, "name_or_path", "") or type(model).__name__

    dataset = build_dataset_for_run(config, model.config)
    names = dataset.sequence_names()
    if not names:
        raise ValueError(
            f"No {config.dataset} sequence found under {config.root!r} (see docs/evaluation.md for the layouts)."
        )
    protocol = evaluation_protocol(config, dataset)
    _check_crop_fits(protocol, dataset)
    signature = run_signature(config, dataset, protocol, model, model_id)
    out_dir = Path(config.out_dir)

    # The main process decides what is pending and tells the others, so every rank runs the same rounds even
    # when the output folder is only visible to the main process.
    plan: tuple[list[str], list[str], str | None] = ([], [], None)
    if state.is_main_process:
        done, error = load_finished(out_dir, names, signature, config.overwrite)
        plan = ([name for name in names if name not in done], list(done), error)
    pending, skipped, error = broadcast(plan, state)
    if error is not None:
        raise ValueError(error)
    if skipped:
        logger.info("Skipping %d sequence(s) already in %s.", len(skipped), out_dir)

    rounds = _evaluate_pending(model, dataset, pending, protocol, config, signature, device, state)
    evaluated, failed, own_records = rounds
    if not state.is_main_process:
        state.wait_for_everyone()
        return EvaluationResult(own_records, {}, evaluated, skipped, failed, "", out_dir)

    groups = protocol["metrics"]
    records = read_records(out_dir, names, failed)
    mean = summarize(records, groups)
    notes = report_notes(signature, device, state.num_processes, dataset.protocol(), failed)
    table = format_markdown_table(records, groups, mean, title=f"{config.dataset} evaluation", notes=notes)
    summary_path = write_summary(out_dir, asdict(config), signature, records, mean, failed, names)
    (out_dir / TABLE_FILE).write_text(table)
    logger.info(
        "Wrote %s and %s (%d sequences, %d failed).", out_dir / TABLE_FILE, summary_path, len(records), len(failed)
    )
    state.wait_for_everyone()
    return EvaluationResult(records, mean, evaluated, skipped, failed, table, out_dir)


def _run_device(config: EvaluationConfig, state: PartialState) -> torch.device:
    device = resolve_device(config.device) if config.device is not None else state.device
    if device.type == "cpu":
        # accelerate names the CPU "cpu:0" in multi-process runs; the model's streaming camera path is not bitwise
        # identical for "cpu" and "cpu:0", and single- and multi-process runs must give the same numbers.
        device = torch.device("cpu")
    if config.device is not None and state.num_processes > 1 and device.type != "cpu":
        logger.warning("`device=%s` overrides the accelerate device in a %d-process run.", device, state.num_processes)
    return device


def _prepare_model(config: EvaluationConfig, model: StreamVGGTModel | None, device: torch.device) -> StreamVGGTModel:
    from ..precision import cast_for_inference

    dtype = resolve_dtype(config.dtype, device)  # "auto" is printed once
    if model is None:
        if config.model is None:
            raise ValueError("Pass a model object or `model` (a folder, Hub repo id or checkpoint) in the config.")
        model = load_model(config.model, device, dtype)
    elif model.device != device or model.dtype != dtype:
        model.to(device=device)  # type: ignore[call-arg, unused-ignore]  # transformers' untyped `to`
        cast_for_inference(model, dtype)  # once, the float32 modules kept (`precision.FLOAT32_MODULES`)
    model.eval()  # no-op for loaded models; dropout-free inference for a model passed in training mode
    return model


def _check_crop_fits(protocol: dict[str, Any], dataset: BaseSequenceDataset) -> None:
    # Caught here rather than per sequence, before any model time is spent.
    crop_size = protocol.get("crop_size")
    if crop_size is not None and dataset.resolution is not None and crop_size > min(dataset.resolution):
        raise ValueError(
            f"The {crop_size}x{crop_size} central crop does not fit {dataset.resolution[0]}x{dataset.resolution[1]} "
            "frames; pass `crop_size='full'` (CLI: --crop-size full) or a smaller crop."
        )


def _evaluate_pending(
    model: StreamVGGTModel,
    dataset: BaseSequenceDataset,
    pending: list[str],
    protocol: dict[str, Any],
    config: EvaluationConfig,
    signature: dict[str, Any],
    device: torch.device,
    state: PartialState,
) -> tuple[list[str], dict[str, str], list[dict[str, Any]]]:
    """Rounds of one sequence per process; the main process writes each round's records as they are gathered.

    Returns the sequences evaluated, those that failed (name -> message) and this process's own records.
    """
    out_dir = Path(config.out_dir)
    cache_overrides = config.cache_overrides(model_budget(model))
    evaluated: list[str] = []
    failed: dict[str, str] = {}
    own_records: list[dict[str, Any]] = []
    for round_start in range(0, len(pending), state.num_processes):
        index = round_start + state.process_index
        outcome: dict[str, Any] | None = None
        if index < len(pending):
            name = pending[index]
            logger.info("[process %d] %s (%d/%d)", state.process_index, name, index + 1, len(pending))
            try:
                outcome = evaluate_sequence(model, dataset, name, protocol, cache_overrides, device)
                outcome.update({"signature": signature, "process_index": state.process_index})
                own_records.append(outcome)
            except Exception as exception:  # noqa: BLE001
                # One failing sequence must not leave the other ranks waiting in gather_object: report it instead.
                # The traceback is for debugging (-v); the message goes into the table notes and the exit status.
                logger.error(
                    "[process %d] %s failed: %s",
                    state.process_index,
                    name,
                    exception,
                    exc_info=logger.isEnabledFor(logging.INFO),
                )
                outcome = {"sequence": name, "error": f"{type(exception).__name__}: {exception}"}
        for item in gather(outcome, state):
            if item is None:
                continue
            if "error" in item:
                failed[item["sequence"]] = item["error"]
                if state.is_main_process and config.overwrite:
                    # A result of the previous settings must not stand in for the failed re-evaluation.
                    sequence_path(out_dir, item["sequence"]).unlink(missing_ok=True)
                continue
            evaluated.append(item["sequence"])
            if state.is_main_process:
                write_json(sequence_path(out_dir, item["sequence"]), item)
    return evaluated, failed, own_records
