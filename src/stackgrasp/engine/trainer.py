"""The training engine shared by both stages.

A :class:`TrainTask` says what to build and how to score it; the :class:`Trainer` does the
rest: seeded data order, optimiser and learning-rate schedule, bf16 autocast where the
hardware computes bf16 natively (``train.amp``), optional
EMA of the weights, a progress bar, validation every epoch, ``last.pt`` / ``best.pt`` written
atomically after every epoch, exact resume after an interruption (Ctrl-C or a lost machine
costs at most the epoch in progress), and DDP under ``torchrun``
(gloo on CPU, nccl on GPUs). Everything a run needs to restart is in ``last.pt``.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import asdict, dataclass
from os import PathLike
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from stackgrasp.errors import StackgraspError
from stackgrasp.utils.io import torch_save_atomic, write_json_atomic


@dataclass
class TrainConfig:
    """Optimisation settings (the task's model/data settings live in the task's own config)."""

    epochs: int = 100
    batch_size: int = 16  # per process
    optimizer: str = "adamw"  # sgd | adam | adamw
    lr: float = 1e-3
    weight_decay: float = 1e-4
    momentum: float = 0.9
    scheduler: str = "cosine"  # cosine | exponential | constant
    gamma: float = 0.9  # exponential: lr x gamma after each epoch (the paper's stage-1 schedule)
    warmup_epochs: float = 1.0
    min_lr_ratio: float = 0.01  # cosine floor, as a fraction of lr
    amp: str = "auto"  # auto (bf16 where native, see resolve_amp) | bf16 | off
    ema: float = 0.0  # EMA decay per optimiser step; 0 = off
    ema_tau: float = 0.0  # EMA warm-up in optimiser steps: decay_t = ema (1 - exp(-t / ema_tau)); 0 = none
    grad_clip: float = 10.0  # max gradient norm; 0 = off
    workers: int = 0  # DataLoader worker processes
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # torch intra-op threads on CPU; 0 = leave as is
    val_every: int = 1  # validate every N epochs and after the last; 0 = never (no best.pt)


AMP_MODES = ("auto", "bf16", "off")


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively: a CUDA device with bf16 support, or a CPU with
    AVX-512 BF16 or AMX. Elsewhere bf16 autocast is emulated; on an AVX2-only CPU a training step
    of the Cornell G-ResNet took 11x as long in bf16 as in fp32 (``stackgrasp bench grasp-train``)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    checks = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if all(c is None for c in checks):  # older torch: oneDNN's own (AVX-512 core) test
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return any(bool(c()) for c in checks if c is not None)


class AmpChoice(NamedTuple):
    """What ``train.amp`` means on one device."""

    bf16: bool  # run the training step under bf16 autocast
    emulated: bool  # bf16 without native hardware support (slow)
    note: str  # one line for the log


def resolve_amp(amp: str, device: torch.device) -> AmpChoice:
    """``train.amp`` on ``device``: ``off`` -> fp32; ``bf16`` -> bf16 (flagged ``emulated`` where
    the device has no native bf16); ``auto`` -> bf16 only where native."""
    if amp not in AMP_MODES:
        raise StackgraspError(f"train.amp must be one of {', '.join(AMP_MODES)}, got {amp!r}")
    if amp == "off":
        return AmpChoice(False, False, "fp32 (train.amp=off)")
    native = native_bf16(device)
    if amp == "auto":
        kind = "bf16" if native else "fp32"
        return AmpChoice(native, False, f"{kind} (train.amp=auto: {'' if native else 'no '}native bf16 on this {device.type})")
    if native:
        return AmpChoice(True, False, "bf16 (train.amp=bf16)")
    return AmpChoice(True, True, (
        f"bf16 (train.amp=bf16) although this {device.type} has no native bf16: autocast is emulated and "
        "can be several times slower than train.amp=off or auto"
    ))


class TrainTask(Protocol):
    """What a stage contributes to training."""

    def build_model(self) -> nn.Module: ...

    def train_dataset(self) -> Dataset: ...

    def collate(self, batch: list) -> Any: ...

    def loss(self, model: nn.Module, batch: Any, device: torch.device) -> dict[str, torch.Tensor]:
        """Loss dict with key ``loss`` (the model in train mode)."""
        ...

    def evaluate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        """Validation metrics with key ``fitness`` (higher is better)."""
        ...

    def checkpoint(self, model: nn.Module, half: bool = False) -> dict[str, Any]:
        """A self-contained checkpoint payload (weights + model config)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The task's full config (stored in checkpoints)."""
        ...


def unwrap_model(model: nn.Module) -> nn.Module:
    """The bare model inside a ``DistributedDataParallel`` wrapper (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


class ModelEMA:
    """Exponential moving average of a model's floating-point state (weights and BN stats).

    With ``tau > 0`` the decay ramps up as ``decay (1 - exp(-updates / tau))``, so the average
    follows the fast early changes of a from-scratch run instead of keeping the random init
    (with a constant 0.999, 75 % of the average is still the init after 280 steps).
    """

    def __init__(self, model: nn.Module, decay: float, tau: float = 0.0):
        self.decay = decay
        self.tau = tau
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def current_decay(self) -> float:
        """The decay the next :meth:`update` applies."""
        if self.tau <= 0:
            return self.decay
        return self.decay * (1.0 - math.exp(-(self.updates + 1) / self.tau))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.current_decay()
        self.updates += 1
        for k, v in model.state_dict().items():
            if v.is_floating_point():
                self.state[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.state[k].copy_(v)


def lr_factor(cfg: TrainConfig, epoch_progress: float) -> float:
    """Learning-rate multiplier at fractional epoch ``epoch_progress`` (0 = start)."""
    warm = cfg.warmup_epochs
    if warm > 0 and epoch_progress < warm:
        w = (epoch_progress + 1e-9) / warm
    else:
        w = 1.0
    if cfg.scheduler == "constant":
        f = 1.0
    elif cfg.scheduler == "exponential":
        f = cfg.gamma ** math.floor(epoch_progress)
    elif cfg.scheduler == "cosine":
        t = min(max((epoch_progress - warm) / max(cfg.epochs - warm, 1e-9), 0.0), 1.0)
        f = cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))
    else:
        raise StackgraspError(f"train.scheduler must be cosine, exponential or constant, got {cfg.scheduler!r}")
    return w * f


def _make_optimizer(cfg: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, nesterov=True)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(groups, lr=cfg.lr)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=cfg.lr)
    raise StackgraspError(f"train.optimizer must be sgd, adam or adamw, got {cfg.optimizer!r}")


class Trainer:
    """Runs a :class:`TrainTask` under a :class:`TrainConfig`, writing into ``out_dir``.

    Files: ``last.pt`` (weights + optimiser + progress: resume point), ``best.pt`` (weights of
    the best validation fitness, loadable by ``--weights``), ``results.json`` (per-epoch
    losses, metrics, times), ``config.yaml`` is written by the caller.
    """

    def __init__(self, task: TrainTask, cfg: TrainConfig, out_dir: str | PathLike[str], resume: bool = True, quiet: bool = False):
        self.task = task
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.resume = resume
        self.quiet = quiet
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.rank = int(os.environ.get("RANK", "0"))
        self.world = int(os.environ.get("WORLD_SIZE", "1"))

    # -------------------------------------------------------------------- setup
    def _device(self) -> torch.device:
        if self.cfg.device == "auto":
            if torch.cuda.is_available():
                return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            return torch.device("cpu")
        if self.cfg.device == "cuda" and not torch.cuda.is_available():
            raise StackgraspError("train.device=cuda but no CUDA device is available")
        return torch.device(self.cfg.device)

    def _init_distributed(self, device: torch.device) -> None:
        if self.distributed and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def _log(self, msg: str) -> None:
        if self.is_main and not self.quiet:
            tqdm.write(msg)

    # ---------------------------------------------------------------------- run
    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        device = self._device()
        amp = resolve_amp(cfg.amp, device)  # a bad value fails before any work
        if cfg.val_every < 0:
            raise StackgraspError(f"train.val_every must be >= 0 (0: never validate), got {cfg.val_every}")
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self._init_distributed(device)
        torch.manual_seed(cfg.seed + self.rank)
        self.out_dir.mkdir(parents=True, exist_ok=True)

        model = self.task.build_model().to(device)
        optimizer = _make_optimizer(cfg, model)
        ema = ModelEMA(model, cfg.ema, cfg.ema_tau) if cfg.ema > 0 else None
        start_epoch, best, history = 0, -math.inf, []
        last_path = self.out_dir / "last.pt"
        if self.resume and last_path.is_file():
            ckpt = torch.load(last_path, map_location=device, weights_only=False)
            state = ckpt["train_state"]
            model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()})
            optimizer.load_state_dict(state["optimizer"])
            if ema is not None and state.get("ema") is not None:
                ema.state = {k: v.to(device) for k, v in state["ema"].items()}
                ema.updates = int(state.get("ema_updates", 0))
            start_epoch, best, history = state["epoch"], state["best_fitness"], state["history"]
            torch.set_rng_state(state["torch_rng"])
            self._log(f"resumed from {last_path} at epoch {start_epoch}/{cfg.epochs}")
        if start_epoch >= cfg.epochs:
            self._log(f"nothing to do: {last_path} has finished {start_epoch} of {cfg.epochs} epochs")
            return {"best_fitness": best, "history": history, "epochs": start_epoch}

        train_model: nn.Module = model
        if self.distributed:
            train_model = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

        dataset = self.task.train_dataset()
        sampler = DistributedSampler(dataset, num_replicas=self.world, rank=self.rank, shuffle=True, seed=cfg.seed, drop_last=True)
        loader = DataLoader(
            dataset,
            batch_size=cfg.batch_size,
            sampler=sampler,
            num_workers=cfg.workers,
            collate_fn=self.task.collate,
            drop_last=True,
            persistent_workers=False,  # workers must see set_epoch: each epoch re-creates them
        )
        if len(loader) == 0:
            raise StackgraspError(
                f"the training set has {len(dataset)} samples: fewer than one batch of {cfg.batch_size} per process"
            )
        amp_used = "bf16" if amp.bf16 else "off"
        self._log(f"autocast: {amp.note}")
        if self.quiet and amp.emulated:
            warnings.warn(amp.note, stacklevel=2)
        steps = len(loader)
        epoch = start_epoch
        try:
            for epoch in range(start_epoch, cfg.epochs):
                sampler.set_epoch(epoch)
                if hasattr(dataset, "set_epoch"):
                    dataset.set_epoch(epoch)
                model.train()
                sums: dict[str, float] = {}
                t0 = time.perf_counter()
                bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not self.is_main or self.quiet, leave=False)
                for i, batch in enumerate(bar):
                    f = lr_factor(cfg, epoch + i / steps)
                    for g in optimizer.param_groups:
                        g["lr"] = cfg.lr * f
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp.bf16):
                        losses = self.task.loss(train_model, batch, device)
                    loss = losses["loss"]
                    if not torch.isfinite(loss):
                        raise StackgraspError(f"loss became {float(loss)} at epoch {epoch + 1}, step {i + 1}; lower train.lr")
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if cfg.grad_clip > 0:
                        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                    optimizer.step()
                    if ema is not None:
                        ema.update(model)
                    for k, v in losses.items():
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
                    bar.set_postfix(loss=f"{sums['loss'] / (i + 1):.3f}", lr=f"{cfg.lr * f:.2e}")
                train_time = time.perf_counter() - t0
                record: dict[str, Any] = {
                    "epoch": epoch + 1,
                    "train_seconds": train_time,
                    "images_per_second": steps * cfg.batch_size * self.world / max(train_time, 1e-9),
                    "lr": cfg.lr * lr_factor(cfg, epoch + 1 - 1e-9),
                    "amp": amp_used,
                    **{f"train_{k}": v / steps for k, v in sums.items()},
                }
                last_epoch = epoch + 1 == cfg.epochs
                if self.is_main and cfg.val_every > 0 and ((epoch + 1) % cfg.val_every == 0 or last_epoch):
                    eval_model = self._eval_model(model, ema)
                    t1 = time.perf_counter()
                    metrics = self.task.evaluate(eval_model, device)
                    record.update({f"val_{k}": v for k, v in metrics.items()}, val_seconds=time.perf_counter() - t1)
                    if metrics["fitness"] > best:
                        best = metrics["fitness"]
                        torch_save_atomic(
                            {**self.task.checkpoint(eval_model), "epoch": epoch + 1, "metrics": metrics, "task_config": self.task.describe()},
                            self.out_dir / "best.pt",
                        )
                        record["best"] = True
                history.append(record)
                if self.is_main:
                    self._save_last(model, optimizer, ema, epoch + 1, best, history)
                    write_json_atomic(self.out_dir / "results.json", {"best_fitness": best, "history": history})
                    self._log(
                        f"epoch {epoch + 1}/{cfg.epochs}  loss {record['train_loss']:.4f}  "
                        + "  ".join(f"{k} {v:.4f}" for k, v in record.items() if k.startswith("val_") and isinstance(v, float))
                        + f"  {record['images_per_second']:.1f} img/s" + ("  *best*" if record.get("best") else "")
                    )
                if self.distributed:
                    dist.barrier()
        except KeyboardInterrupt:
            # last.pt still holds the last finished epoch: resuming repeats the interrupted one
            # exactly as it would have run (the few steps done in it are dropped)
            self._log(
                f"interrupted in epoch {epoch + 1}: {last_path} holds the {epoch} finished epoch(s); "
                "run the same command again to resume"
            )
            raise
        finally:
            if self.distributed and dist.is_initialized():
                dist.destroy_process_group()
        return {"best_fitness": best, "history": history, "epochs": cfg.epochs}

    def _eval_model(self, model: nn.Module, ema: ModelEMA | None) -> nn.Module:
        if ema is None:
            return model
        import copy

        m = copy.deepcopy(model)
        m.load_state_dict(ema.state)
        return m

    def _save_last(self, model: nn.Module, optimizer, ema: ModelEMA | None, epoch: int, best: float, history: list) -> None:
        payload = self.task.checkpoint(model)
        payload["task_config"] = self.task.describe()
        payload["train_state"] = {
            "epoch": epoch,
            "optimizer": optimizer.state_dict(),
            "ema": ema.state if ema is not None else None,
            "ema_updates": ema.updates if ema is not None else 0,
            "best_fitness": best,
            "history": history,
            "torch_rng": torch.get_rng_state(),
            "train_config": asdict(self.cfg),
        }
        torch_save_atomic(payload, self.out_dir / "last.pt")
