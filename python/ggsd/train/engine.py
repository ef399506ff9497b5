"""The GGSD training loop (paper §3.3–3.5): plain functions, no hook framework.

Stage 1 (``train.stage1_epochs``, geometry guided distillation): ``L_d = w_p L_p + w_sp L_sp``.
Stage 2 (``train.stage2_epochs``, geometry guided self-distillation): an EMA copy of the network
(initialised from the stage-1 weights when stage 2 starts) labels every point with its most
similar class-name embedding, labels are replaced by the majority vote within each superpoint,
and ``L = L_d + w_sd L_sd`` with ``L_sd`` the cross-entropy of the online model's cosine logits
/ τ. The ablation switches of the paper's Tables 4/5 are ``train.superpoint_loss``,
``train.self_distillation``, ``train.voting`` and ``train.supervision`` (ema / frozen / teacher).

Losses are means over the points (superpoints) of the whole global batch, also under DDP: each
process scales its local mean by its share of the global count, so N processes with
``batch_size / N`` scenes each reproduce the single-process run.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Optional

import torch
from torch import nn
from tqdm.auto import tqdm

from ggsd import losses
from ggsd.builders import build_model, build_source, class_embeddings, label_texts
from ggsd.config import Config, save_config, to_toml
from ggsd.errors import ConfigError
from ggsd.io import atomic_write_text
from ggsd.loader.batch import DistillBatch, collate
from ggsd.loader.dataloader import make_loader
from ggsd.loader.dataset import DistillationDataset
from ggsd.loader.transforms import build_transforms
from ggsd.nn.sync_batchnorm import convert_sync_batchnorm
from ggsd.train import checkpoint as ckpt
from ggsd.train import distributed
from ggsd.train.ema import ModelEMA
from ggsd.train.guard import StepGuard

IGNORE = -100


@dataclass
class TrainState:
    """Everything that changes during a run and is checkpointed."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    ema: Optional[ModelEMA] = None
    frozen: Optional[nn.Module] = None
    epoch: int = 0  # epochs completed
    history: list[dict[str, float]] = field(default_factory=list)


@dataclass(frozen=True)
class TrainResult:
    """Where a run left its outputs."""

    output_dir: Path
    checkpoint: Path
    history: list[dict[str, float]]


def seed_everything(seed: int, deterministic: bool) -> None:
    """Seeds torch; in deterministic mode also forces deterministic kernels."""
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False


def lr_lambda(
    schedule: str,
    total_steps: int,
    stage1_steps: int = 0,
    stage2_scale: float = 1.0,
    decay_fraction: float = 1.0,
    stage2_decay_fraction: float = 1.0,
) -> Callable[[int], float]:
    """Multiplier of the base lr at a step (0-based), times ``stage2_scale`` in stage 2.

    ``"constant"``; ``"poly"``: OpenScene's ``(1 − step / total)^0.9`` over the whole run;
    ``"poly_per_stage"``: within each stage, constant and then that decay to 0 over the stage's
    last ``decay_fraction`` (stage 1) or ``stage2_decay_fraction`` (stage 2) of steps,
    restarting at stage 2. Stage 1 then ends converged whether or not a stage 2 follows, so a
    stage-1-only run (the ablation's geometry-guided row) and the stage 1 of a two-stage run are
    the same model.
    """

    def stage(step: int) -> float:
        return stage2_scale if step >= stage1_steps else 1.0

    def poly(step: int, steps: int) -> float:
        return max(0.0, 1.0 - step / max(1, steps)) ** 0.9

    def cooled(step: int, steps: int, fraction: float) -> float:
        decay = max(1, round(fraction * steps))
        return poly(max(0, step - (steps - decay)), decay)

    if schedule == "constant":
        return stage
    if schedule == "poly_per_stage":
        return lambda step: (
            cooled(step, stage1_steps, decay_fraction)
            if step < stage1_steps or total_steps <= stage1_steps
            else stage2_scale
            * cooled(step - stage1_steps, total_steps - stage1_steps, stage2_decay_fraction)
        )
    return lambda step: stage(step) * poly(step, total_steps)


def stage_of(epoch: int, config: Config) -> int:
    """1 for the first ``stage1_epochs`` epochs (0-based ``epoch``), else 2."""
    return 1 if epoch < config.train.stage1_epochs else 2


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def _point_features(model: nn.Module, batch: DistillBatch) -> torch.Tensor:
    return model(batch.input).to_points().float()


def amp_dtype(config: Config, device: torch.device) -> Optional[torch.dtype]:
    """The autocast dtype of a run on ``device`` (None: full precision).

    Mixed precision is used on CUDA only (``train.amp``); CPU runs stay in float32, so CPU
    results do not depend on the CPU's bfloat16 support.
    """
    if not config.train.amp or device.type != "cuda":
        return None
    return torch.float16 if config.train.amp_dtype == "float16" else torch.bfloat16


def autocast(device: torch.device, dtype: Optional[torch.dtype]) -> Any:
    """``torch.autocast`` on ``device`` in ``dtype``, or a disabled one when ``dtype`` is None."""
    if dtype is None:
        return torch.autocast(device.type, enabled=False)
    return torch.autocast(device.type, dtype=dtype)


def builds_maps_on_device(device: torch.device) -> bool:
    """Whether kernel maps are built on ``device`` in the main process (CUDA).

    Otherwise (CPU) the loader's workers build them in Rust beside the batch.
    """
    return device.type == "cuda"


def pseudo_targets(
    batch: DistillBatch,
    config: Config,
    text: torch.Tensor,
    state: TrainState,
    dtype: Optional[torch.dtype] = None,
) -> torch.Tensor:
    """(N,) stage-2 targets: class ids from the configured source, voted within superpoints.

    The EMA (or frozen) model runs under the same autocast ``dtype`` as the online model.
    """
    valid: Optional[torch.Tensor] = None
    device = batch.feature_mask.device
    with torch.no_grad():
        if config.train.supervision == "teacher":
            labels = torch.full(
                (batch.num_points,), 0, dtype=torch.long, device=batch.feature_mask.device
            )
            if batch.features_2d.shape[0]:
                labels[batch.feature_mask] = losses.pseudo_labels(batch.features_2d, text)
            valid = batch.feature_mask
        else:
            source = state.ema if config.train.supervision == "ema" else state.frozen
            if source is None:  # pragma: no cover - created when stage 2 starts
                raise RuntimeError("stage 2 has no pseudo-label model")
            with autocast(device, dtype):
                source_features = _point_features(source, batch)
            labels = losses.pseudo_labels(source_features, text)
        if config.train.voting:
            return losses.superpoint_vote(
                labels, batch.superpoint_ids, text.shape[0], valid=valid, ignore_index=IGNORE
            )
        if valid is not None:
            labels = labels.masked_fill(~valid, IGNORE)
        return labels


def batch_losses(
    batch: DistillBatch,
    features: torch.Tensor,
    config: Config,
    stage: int,
    text: Optional[torch.Tensor],
    state: TrainState,
    info: distributed.DistInfo,
    dtype: Optional[torch.dtype] = None,
) -> dict[str, torch.Tensor]:
    """The weighted loss terms of one batch, each a global-batch mean (see module doc).

    ``dtype`` is the run's autocast dtype (the stage-2 pseudo-label model runs under it too).
    """
    t = config.train

    def global_mean(local_mean: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        total = distributed.all_reduce_sum(count.float(), info)
        share = count.float() * info.world_size / total.clamp(min=1)
        return local_mean * share

    terms: dict[str, torch.Tensor] = {}
    mask = batch.feature_mask
    if batch.features_2d.dtype != torch.float32:
        # Teacher features travel as float16 (half the copy); the losses compare in float32.
        batch = replace(batch, features_2d=batch.features_2d.float())
    terms["pixel"] = t.weight_pixel * global_mean(
        losses.pixel_point_loss(features, batch.features_2d, mask), mask.sum()
    )
    if t.superpoint_loss:
        seen = torch.unique(batch.superpoint_ids[mask]).numel()
        terms["superpoint"] = t.weight_superpoint * global_mean(
            losses.superpoint_loss(features, batch.features_2d, mask, batch.superpoint_ids),
            torch.tensor(seen, device=features.device),
        )
    if stage == 2 and t.self_distillation:
        if text is None:  # pragma: no cover - built when stage 2 is configured
            raise RuntimeError("self-distillation needs text embeddings")
        targets = pseudo_targets(batch, config, text, state, dtype)
        terms["self_distillation"] = t.weight_self_distillation * global_mean(
            losses.self_distillation_loss(features, text, targets, t.temperature, IGNORE),
            (targets != IGNORE).sum(),
        )
    return terms


def prepare_batch(batch: DistillBatch, model: nn.Module, device: torch.device) -> DistillBatch:
    """``batch`` on ``device``, with every kernel map of ``model`` built there.

    Batches for CUDA come from the loader without kernel maps (:func:`collate_for`); the maps
    are built here, on the GPU, from the coordinates. CPU batches carry the Rust maps built in
    the loader's workers, and this only moves them.
    """
    batch = batch.to(device, non_blocking=True)
    if builds_maps_on_device(device):
        batch.input.precompute(_unwrap(model))
    return batch


def train_step(
    state: TrainState,
    batch: DistillBatch,
    config: Config,
    *,
    stage: int,
    text: Optional[torch.Tensor],
    info: distributed.DistInfo,
    scaler: Optional[torch.amp.GradScaler],
    guard: Optional[StepGuard] = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One optimiser step on ``batch`` (from the loader); returns the loss terms and their sum.

    ``guard`` stops a diverged run before its step is applied (:mod:`ggsd.train.guard`).

    The forward (and, in stage 2, the pseudo-label model's forward) runs under the run's
    autocast (:func:`amp_dtype`); ``scaler`` is the float16 :class:`~torch.amp.GradScaler`, or
    None (float32, or bfloat16 which needs no scaling).
    """
    model, device = state.model, info.device
    dtype = amp_dtype(config, device)
    batch = prepare_batch(batch, model, device)
    with autocast(device, dtype):
        features = _point_features(model, batch)
    terms = batch_losses(batch, features, config, stage, text, state, info, dtype)
    loss = torch.stack(list(terms.values())).sum()
    if guard is not None:
        guard.check_loss(loss, batch.names)
    state.optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scale = scaler.get_scale()
        scaler.scale(loss).backward()
        scaler.step(state.optimizer)
        scaler.update()
        if guard is not None:
            guard.check_amp_step(scale, scaler.get_scale(), batch.names)
    else:
        loss.backward()
        state.optimizer.step()
    state.scheduler.step()
    if state.ema is not None:
        state.ema.update(_unwrap(model))
    return terms, loss


def collate_for(config: Config, model: nn.Module, device: torch.device) -> Callable[..., Any]:
    """The loader's collate function for a run on ``device``.

    On CPU the workers build every kernel map of ``model`` (Rust) beside the batch; on CUDA
    batches carry coordinates and features only and :func:`prepare_batch` builds the maps on
    the GPU.
    """
    keys = () if builds_maps_on_device(device) else tuple(_unwrap(model).kernel_map_keys())  # type: ignore[operator]
    return functools.partial(
        collate,
        voxel_size=config.data.voxel_size,
        input_kind=config.data.input_features,
        map_keys=keys,
    )


def grad_scaler(config: Config, device: torch.device) -> Optional[torch.amp.GradScaler]:
    """A GradScaler for float16 autocast on CUDA, else None."""
    if amp_dtype(config, device) == torch.float16:
        return torch.amp.GradScaler(device.type)
    return None


def train_one_epoch(
    state: TrainState,
    loader: torch.utils.data.DataLoader,
    config: Config,
    *,
    stage: int,
    text: Optional[torch.Tensor],
    info: distributed.DistInfo,
    scaler: Optional[torch.amp.GradScaler],
    progress: bool = True,
) -> dict[str, float]:
    """One pass over ``loader``; returns the epoch's mean loss terms and its duration."""
    model, device = state.model, info.device
    model.train()
    sums: dict[str, float] = {}
    steps = 0
    start = time.perf_counter()
    bar = tqdm(
        loader,
        desc=f"epoch {state.epoch + 1} (stage {stage})",
        disable=not (progress and info.is_main),
        leave=False,
        dynamic_ncols=True,
    )
    guard = StepGuard(state.epoch + 1, amp=scaler is not None)
    for batch in bar:
        terms, loss = train_step(
            state, batch, config, stage=stage, text=text, info=info, scaler=scaler, guard=guard
        )
        if not guard.counts():  # an AMP step with a non-finite loss: counted as skipped
            continue
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + float(value.detach())
        sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
        steps += 1
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
    if info.distributed:
        # Each process's terms are its share of the global mean: their average over processes
        # is the global batch's value.
        names = sorted(sums)
        total = torch.tensor([sums[n] for n in names], dtype=torch.float64, device=device)
        total = distributed.all_reduce_sum(total, info) / info.world_size
        sums = dict(zip(names, total.tolist()))
    metrics = {name: value / max(steps, 1) for name, value in sums.items()}
    metrics["amp_skipped_steps"] = float(guard.skipped)
    metrics["seconds"] = time.perf_counter() - start
    metrics["lr"] = float(state.optimizer.param_groups[0]["lr"])
    return metrics


def _begin_stage2(state: TrainState, config: Config) -> None:
    base = _unwrap(state.model)
    if state.epoch == config.train.stage1_epochs and config.train.stage2_fresh_optimizer:
        # The first stage-2 epoch (a run resumed later in stage 2 keeps its saved moments).
        state.optimizer.state.clear()
    if state.ema is None and config.train.supervision == "ema":
        state.ema = ModelEMA(base, config.train.ema_momentum)
    if state.frozen is None and config.train.supervision == "frozen":
        state.frozen = copy.deepcopy(base).eval()
        for p in state.frozen.parameters():
            p.requires_grad_(False)


def _state_dict(state: TrainState, config: Config) -> dict[str, Any]:
    return {
        "epoch": state.epoch,
        "model": _unwrap(state.model).state_dict(),
        "ema": None if state.ema is None else state.ema.module.state_dict(),
        "frozen": None if state.frozen is None else state.frozen.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "rng": ckpt.rng_state(),
        "history": state.history,
        "config": to_toml(config),
    }


def _restore(state: TrainState, saved: dict[str, Any], config: Config) -> None:
    _unwrap(state.model).load_state_dict(saved["model"])
    state.optimizer.load_state_dict(saved["optimizer"])
    state.scheduler.load_state_dict(saved["scheduler"])
    state.epoch = int(saved["epoch"])
    state.history = list(saved["history"])
    if saved.get("ema") is not None:
        state.ema = ModelEMA(_unwrap(state.model), config.train.ema_momentum)
        state.ema.module.load_state_dict(saved["ema"])
    if saved.get("frozen") is not None:
        _begin_stage2(state, config)
        if state.frozen is not None:
            state.frozen.load_state_dict(saved["frozen"])
    ckpt.set_rng_state(saved["rng"])


def build_state(
    config: Config, info: distributed.DistInfo, total_steps: int, stage1_steps: int = 0
) -> TrainState:
    """Model (on ``info.device``, DDP-wrapped when distributed), optimiser and schedule."""
    torch.manual_seed(config.experiment.seed)
    model: nn.Module = build_model(config).to(info.device)
    if info.distributed:
        # Batch statistics over the global batch, as in a single process (CPU and CUDA).
        model = convert_sync_batchnorm(model)
        model = nn.parallel.DistributedDataParallel(
            model, device_ids=[info.device.index] if info.device.type == "cuda" else None
        )
    optimizer = torch.optim.Adam(
        model.parameters(), lr=config.train.lr, weight_decay=config.train.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lr_lambda(
            config.train.lr_schedule,
            total_steps,
            stage1_steps,
            config.train.stage2_lr_scale,
            config.train.lr_decay_fraction,
            config.train.stage2_lr_decay_fraction,
        ),
    )
    return TrainState(model, optimizer, scheduler)


class _Logger:
    """JSON-lines metrics on rank 0, plus TensorBoard scalars when tensorboard is installed."""

    def __init__(self, output_dir: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.path = output_dir / "metrics.jsonl"
        self.writer: Any = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(output_dir / "tensorboard"))
            except ImportError:  # tensorboard is optional
                self.writer = None

    def log(self, epoch: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        previous = self.path.read_text(encoding="utf-8") if self.path.exists() else ""
        line = json.dumps({"epoch": epoch, **metrics})
        atomic_write_text(self.path, previous + line + "\n")
        if self.writer is not None:
            for name, value in metrics.items():
                if isinstance(value, (int, float)) and math.isfinite(value):
                    self.writer.add_scalar(name, value, epoch)
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train(
    config: Config,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch_end: Optional[Callable[[int, dict[str, float]], None]] = None,
    evaluate_fn: Optional[Callable[[nn.Module, Config], dict[str, float]]] = None,
) -> TrainResult:
    """Runs (or, with ``resume``, continues) the two-stage schedule of ``config``.

    Args:
        config: the experiment.
        resume: continue from ``<output_dir>/checkpoints/last.pt`` if it exists.
        progress: show progress bars (rank 0).
        on_epoch_end: called with (epochs completed, metrics) after each checkpoint.
        evaluate_fn: ``(model, config) -> metrics`` run on rank 0 every ``train.eval_every``
            epochs and at the end; its metrics are logged (e.g. val mIoU).

    Returns:
        The output folder, the final checkpoint and the per-epoch history.
    """
    t = config.train
    world = distributed.world_size_from_env()
    if t.batch_size % world:
        raise ConfigError(
            f"train.batch_size ({t.batch_size}) must be divisible by the {world} processes"
        )
    info = distributed.setup(config.experiment.device)
    seed_everything(config.experiment.seed, config.experiment.deterministic)
    output = Path(config.experiment.output_dir)
    local_batch = t.batch_size // info.world_size
    if info.is_main:
        output.mkdir(parents=True, exist_ok=True)
        save_config(config, output / "config.toml")

    needs_sp = t.superpoint_loss or (t.stage2_epochs > 0 and t.self_distillation and t.voting)
    source = build_source(config, config.data.train_split, superpoints=needs_sp)
    dataset = DistillationDataset(
        source,
        build_transforms(config.data.augment, train=True, max_points=t.chunk_points),
        seed=config.experiment.seed,
    )
    total_epochs = t.stage1_epochs + t.stage2_epochs
    steps_per_epoch = math.ceil(len(dataset) / info.world_size / local_batch)
    state = build_state(
        config, info, total_epochs * steps_per_epoch, t.stage1_epochs * steps_per_epoch
    )
    collate_fn = collate_for(config, state.model, info.device)
    text = None
    if t.stage2_epochs > 0 and t.self_distillation:
        text = class_embeddings(config, label_texts(config), cache_dir=output / "text_cache").to(
            info.device
        )

    last = ckpt.last_path(output)
    if resume and last.is_file():
        _restore(state, ckpt.load_checkpoint(last, map_location=info.device), config)
    scaler = grad_scaler(config, info.device)
    logger = _Logger(output, info.is_main)

    try:
        while state.epoch < total_epochs:
            epoch = state.epoch
            stage = stage_of(epoch, config)
            if stage == 2:
                _begin_stage2(state, config)
            dataset.set_epoch(epoch)
            loader = make_loader(
                dataset,
                batch_size=local_batch,
                collate_fn=collate_fn,
                shuffle=True,
                num_workers=config.data.num_workers,
                transport=config.data.worker_transport,
                rank=info.rank,
                world_size=info.world_size,
            )
            metrics = train_one_epoch(
                state,
                loader,
                config,
                stage=stage,
                text=text,
                info=info,
                scaler=scaler,
                progress=progress,
            )
            metrics["stage"] = float(stage)
            state.epoch = epoch + 1
            if evaluate_fn is not None and info.is_main:
                final = state.epoch == total_epochs
                periodic = t.eval_every > 0 and state.epoch % t.eval_every == 0
                if final or periodic:
                    metrics.update(evaluate_fn(_unwrap(state.model), config))
            state.history.append(metrics)
            if info.is_main:
                saved = _state_dict(state, config)
                ckpt.save_checkpoint(last, saved)
                if state.epoch == t.stage1_epochs and t.stage2_epochs > 0:
                    # The stage-1 model: the "geometry guided distillation" result, and the
                    # start of every stage-2 ablation.
                    ckpt.save_checkpoint(ckpt.stage1_path(output), saved)
                logger.log(state.epoch, metrics)
            distributed.barrier(info)
            if on_epoch_end is not None:
                on_epoch_end(state.epoch, metrics)
    finally:
        logger.close()
    return TrainResult(output, last, state.history)
