"""The one trainer: AdamW, warm-up + cosine LR, gradient clipping, EMA weights, mixed tasks, resumable
checkpoints, JSON-lines metrics; one process or ``torchrun`` DDP (gloo on CPU, nccl on GPU).

Determinism: the samples of step ``n`` on rank ``r`` are drawn with a generator seeded by
``(seed, n, r)`` (task mixing by the loader's weights), the loader's chain choice and augmentation
use ``epoch = n``, and the training noise of step ``n`` another generator seeded by ``(seed, n,
r)``. Nothing depends on earlier steps except the weights and optimizer state, which a checkpoint
holds, so ``--resume`` continues exactly as the uninterrupted run would have.

Run folder::

    RUN/config.json         resolved config (policy, train, augment, data)
    RUN/metrics.jsonl       one JSON object per logged step
    RUN/checkpoints/step_XXXXXXX/   model folder + training state (see comok.policy.checkpoint)
    RUN/model/              the latest EMA model folder (what ``comok eval`` and prediction load)
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import json
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from comok.data.loader import AugmentConfig, ComokDataset, LoaderConfig, check_object_weights, collate
from comok.errors import InvalidInputError
from comok.fileio import atomic_write_text
from comok.policy import checkpoint as ckpt
from comok.policy.config import PolicyConfig
from comok.policy.diffusion import NoiseSchedule
from comok.policy.model import ComokPolicy, PolicyInputs
from comok.policy.objective import denoising_loss, inputs_from_batch, target_poses
from comok.policy.pointcloud import make_grouping
from comok.policy.text import TextCache
from comok.tasks import check_task_name


@dataclass(frozen=True)
class TrainConfig:
    """Attributes:
    steps: optimizer steps; batch_size: scenes per step (over all ranks); draws: noise draws per scene.
    lr, weight_decay, warmup (steps), min_lr_ratio (cosine floor), grad_clip (global norm).
    ema_decay: EMA of the weights (what is saved as the model); checkpoint_every, log_every: steps.
    workers: DataLoader processes per rank (grouping and augmentation run there).
    task_weights: task -> mixing weight (None: natural proportions). object_weights: object ->
    weight of its scenes within their task (:attr:`comok.data.loader.LoaderConfig.object_weights`;
    e.g. ``{"box": 3}`` draws a task's box scenes three times as often as its others). seed:
    everything random.
    affordance_weight: loss weight of the held-object stages' keypoint slots (``T_affordance``)
    relative to the frame slots (1: all slots alike).
    """

    steps: int = 20000
    batch_size: int = 16
    draws: int = 4
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup: int = 500
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    checkpoint_every: int = 500
    log_every: int = 25
    workers: int = 1
    task_weights: Mapping[str, float] | None = None
    object_weights: Mapping[str, float] | None = None
    seed: int = 0
    affordance_weight: float = 1.0

    def __post_init__(self) -> None:
        for key in ("steps", "batch_size", "draws", "checkpoint_every", "log_every"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"train.{key}", f"must be an integer >= 1, got {value!r}")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise InvalidInputError("train.workers", f"must be an integer >= 0, got {self.workers!r}")
        for key in ("lr", "grad_clip"):
            if not (math.isfinite(getattr(self, key)) and getattr(self, key) > 0):
                raise InvalidInputError(f"train.{key}", f"must be > 0, got {getattr(self, key)!r}")
        if not (math.isfinite(self.affordance_weight) and self.affordance_weight > 0):
            raise InvalidInputError("train.affordance_weight", f"must be > 0, got {self.affordance_weight!r}")
        if not 0 <= self.ema_decay < 1:
            raise InvalidInputError("train.ema_decay", f"must be in [0, 1), got {self.ema_decay!r}")
        for t in self.task_weights or {}:
            check_task_name(t)
        check_object_weights(self.object_weights, "train.object_weights")


INIT_KEYS = ("init_from", "init_step")
"""Where a run started from ``init`` came from (kept in its saved config across resumes)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; saved as ``RUN/config.json``."""

    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.to_dict(),
            "train": dataclasses.asdict(self.train),
            "augment": dataclasses.asdict(self.augment),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunConfig:
        """Sections ``policy``, ``train``, ``augment``; missing keys take defaults, unknown keys are errors."""
        unknown = sorted(
            set(data)
            - {"policy", "train", "augment", "format", "data", "step", "commit", "horizon_changed_at", *INIT_KEYS}
        )
        if unknown:
            raise InvalidInputError("config", f"unknown sections {unknown}", "use policy, train, augment")

        def build(kind: type[Any], section: str) -> Any:
            values = dict(data.get(section) or {})
            names = {f.name for f in dataclasses.fields(kind)}
            bad = sorted(set(values) - names)
            if bad:
                raise InvalidInputError(f"config.{section}", f"unknown keys {bad}", f"valid keys: {sorted(names)}")
            return kind(**values)

        return cls(build(PolicyConfig, "policy"), build(TrainConfig, "train"), build(AugmentConfig, "augment"))


def load_run_config(path: str | os.PathLike[str] | None) -> RunConfig:
    if path is None:
        return RunConfig()
    p = Path(path)
    try:
        return RunConfig.from_dict(json.loads(p.read_text("utf-8")))
    except FileNotFoundError as exc:
        raise InvalidInputError(str(p), "config file not found") from exc
    except json.JSONDecodeError as exc:
        raise InvalidInputError(str(p), f"not valid JSON ({exc})") from exc


# ---- data ---------------------------------------------------------------------------------------
def step_seed(seed: int, step: int, rank: int) -> int:
    return (seed * 1_000_003 + step) * 1_009 + rank


class StepSampler(torch.utils.data.Sampler[list[tuple[int, int]]]):
    """Batches ``[(index, step), ...]`` for steps ``start .. steps - 1`` of one rank."""

    def __init__(self, weights: Sequence[float], batch: int, seed: int, start: int, steps: int, rank: int) -> None:
        self.weights = torch.as_tensor(weights, dtype=torch.float64)
        self.batch, self.seed, self.start, self.steps, self.rank = batch, seed, start, steps, rank

    def __len__(self) -> int:
        return max(self.steps - self.start, 0)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start, self.steps):
            gen = torch.Generator().manual_seed(step_seed(self.seed, step, self.rank))
            idx = torch.multinomial(self.weights, self.batch, replacement=True, generator=gen)
            yield [(int(i), step) for i in idx]


class StepDataset(torch.utils.data.Dataset[dict[str, Any]]):
    """``dataset[(index, step)]``: the sample with the chain and augmentation of that step."""

    def __init__(self, base: ComokDataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, Any]:
        index, step = key
        self.base.set_epoch(step)
        return self.base[index]


class Collator:
    """Stack samples into network inputs with their token grouping, and the target poses."""

    def __init__(self, texts: TextCache, policy: PolicyConfig) -> None:
        self.texts, self.policy = texts, policy

    def __call__(self, samples: Sequence[Mapping[str, Any]]) -> tuple[PolicyInputs, torch.Tensor]:
        batch = collate(samples)
        x = inputs_from_batch(batch, self.texts)
        x.grouping = make_grouping(self.policy, x.points, x.point_mask, x.regions)
        return x, target_poses(batch)


def dataset_texts(dataset: ComokDataset) -> list[str]:
    """Every task and sub-task text of the dataset's samples."""
    out: set[str] = set()
    for i in range(len(dataset)):
        meta = dataset.meta(i)
        out.add(meta["task_text"])
        out.update(meta["label_texts"])
    return sorted(out)


# ---- the loop -----------------------------------------------------------------------------------
def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to 1, then cosine down to ``min_lr_ratio`` at ``steps``."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    progress = min((step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1), 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


@torch.no_grad()
def update_ema(ema: nn.Module, model: nn.Module, decay: float) -> None:
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(p.detach(), 1 - decay)


def distributed() -> tuple[int, int, torch.device]:
    """``(rank, world size, device)``; starts the process group under ``torchrun``."""
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1, torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    if torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        return rank, world, torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return rank, world, torch.device("cpu")


def load_extended(model: ComokPolicy, source: ComokPolicy) -> None:
    """Copy ``source``'s weights into ``model``, whose config is ``source``'s with
    :data:`~comok.policy.config.EXTENSIONS` possibly switched on (``PolicyConfig.extended``): the
    parameters ``source`` lacks are those extensions' and keep their zero start."""
    _, unexpected = model.load_state_dict(source.state_dict(), strict=False)
    if unexpected:  # the source has an extension on that the config switches off
        raise InvalidInputError(
            "init", f"the model uses parameters {unexpected} the config leaves out", "keep its extensions on"
        )


def latest_checkpoint(run: Path) -> Path | None:
    found = sorted((run / "checkpoints").glob("step_*[0-9]"))
    return found[-1] if found else None


def train(
    data: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: RunConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    max_steps: int | None = None,
    horizon: int | None = None,
    workers: int | None = None,
    init: str | os.PathLike[str] | None = None,
) -> Path:
    """Train (or resume) a run in ``out``; returns the run folder. ``max_steps`` stops early
    (after that many steps of this call) without changing the schedule, e.g. to test resuming.
    ``horizon`` (with ``resume``) moves the end of the run, and with it the cosine schedule, to
    that many steps: the resumed run is then no longer the uninterrupted one, and the saved
    config says so (``train.steps`` and ``horizon_changed_at``). ``workers`` overrides
    ``train.workers`` (also on resume: each batch is drawn from its step's seed, so the number of
    loader processes changes speed only). ``init`` (a model folder, run folder or checkpoint, e.g.
    the shipped default) starts a new run from that model's EMA weights and policy config, with a
    fresh optimizer and schedule: fine-tuning on one's own data; the saved config records it
    (``init_from``, ``init_step``)."""
    run = Path(out)
    rank, world, device = distributed()
    start, state, changed, last, saved = 0, None, None, None, {}
    if resume:
        last = latest_checkpoint(run)
        if last is None:
            raise InvalidInputError(str(run), "nothing to resume: no checkpoints/step_* folder", "drop --resume")
        saved = ckpt.read_config(last)
        config = RunConfig.from_dict(saved)
        state = ckpt.read_state(last / ckpt.STATE)
        start = int(state["step"])
        changed = saved.get("horizon_changed_at")
        if horizon is not None and horizon != config.train.steps:
            if horizon <= start:
                raise InvalidInputError("--steps", f"{horizon} is not after the checkpoint's step {start}")
            config = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=horizon))
            changed = [*(changed or []), start]
    elif horizon is not None:
        raise InvalidInputError("horizon", "only a resumed run can change its number of steps", "set train.steps")
    elif latest_checkpoint(run) is not None:
        raise InvalidInputError(str(run), "already holds checkpoints", "pass --resume, or choose a new --out")
    cfg = config or RunConfig()
    start_from = None
    if init is not None:
        if resume:
            raise InvalidInputError("init", "a resumed run continues its own weights", "drop --init or --resume")
        from comok.policy.checkpoint import load_policy

        start_from = load_policy(init)
        cfg = dataclasses.replace(cfg, policy=start_from.model.cfg.extended(cfg.policy))
    if workers is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, workers=workers))
    tc = cfg.train
    if tc.batch_size % world:
        raise InvalidInputError("train.batch_size", f"{tc.batch_size} is not divisible by {world} processes")

    loader_cfg = LoaderConfig(
        s_max=cfg.policy.s_max,
        k_max=cfg.policy.k_max,
        augment=cfg.augment,
        seed=tc.seed,
        task_weights=tc.task_weights,
        object_weights=tc.object_weights,
    )
    dataset = ComokDataset(data, loader_cfg)
    if len(dataset) == 0:
        raise InvalidInputError(str(data), "no samples with a label set", "generate data with `comok generate`")
    if start_from is not None:
        texts = start_from.texts
    else:
        texts = TextCache() if last is None else TextCache.load(last / ckpt.TEXTS)
    texts.add(dataset_texts(dataset))

    torch.manual_seed(tc.seed)
    model = ComokPolicy(cfg.policy).to(device)
    if start_from is not None:
        load_extended(model, start_from.model)
    ema = copy.deepcopy(model).requires_grad_(False)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, tc))
    if state is not None and last is not None:
        ckpt.load_weights(model, last / ckpt.RAW_WEIGHTS)
        ckpt.load_weights(ema, last / ckpt.WEIGHTS)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    sampler = StepSampler(dataset.sample_weights().tolist(), tc.batch_size // world, tc.seed, start, tc.steps, rank)
    loader = torch.utils.data.DataLoader(
        StepDataset(dataset), batch_sampler=sampler, num_workers=tc.workers, collate_fn=Collator(texts, cfg.policy)
    )
    schedule = NoiseSchedule.for_policy(cfg.policy)
    resolved = {**cfg.to_dict(), "data": [str(p) for p in ([data] if isinstance(data, str | os.PathLike) else data)]}
    if resume and changed:
        resolved["horizon_changed_at"] = changed
    if start_from is not None:
        resolved.update(init_from=str(start_from.path), init_step=start_from.config.get("step"))
    else:  # a resumed fine-tune keeps its record
        resolved.update({k: saved[k] for k in INIT_KEYS if k in saved})
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        truncate_metrics(run / "metrics.jsonl", start)
        atomic_write_text(run / "config.json", json.dumps(resolved, indent=2, sort_keys=True) + "\n")
    writer = tensorboard_writer(run) if rank == 0 else None
    bar = progress_bar(start, tc.steps, progress and rank == 0)
    stop = tc.steps if max_steps is None else min(tc.steps, start + max_steps)
    step, t_last, seen = start, time.perf_counter(), 0
    for x, T0 in loader:
        if step >= stop:
            break
        net.train()
        gen = torch.Generator().manual_seed(step_seed(tc.seed, step, rank) + 7)
        loss, parts = denoising_loss(net, x.to(device), T0.to(device), schedule, tc.draws, gen, tc.affordance_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip))
        optimizer.step()
        scheduler.step()
        update_ema(ema, model, min(tc.ema_decay, (1 + step) / (10 + step)))
        step += 1
        seen += T0.shape[0] * world
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if step % tc.log_every == 0 or step == stop:
            logged: dict[str, float] = {
                "step": step,
                "loss": float(loss.detach()),
                **parts,
                "lr": float(scheduler.get_last_lr()[0]),
                "grad_norm": grad_norm,
            }
            metrics = all_reduce_mean(logged, world)
            now = time.perf_counter()
            metrics["samples_per_s"] = seen / max(now - t_last, 1e-9)
            t_last, seen = now, 0
            if rank == 0:
                append_jsonl(run / "metrics.jsonl", metrics)
                if writer is not None:
                    for k, v in metrics.items():
                        writer.add_scalar(k, v, step)
        if rank == 0 and (step % tc.checkpoint_every == 0 or step == stop):
            save_checkpoint(run, step, model, ema, optimizer, scheduler, texts, resolved)
    if bar is not None:
        bar.close()
    if world > 1:
        dist.barrier()
    return run


def save_checkpoint(
    run: Path,
    step: int,
    model: ComokPolicy,
    ema: ComokPolicy,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    texts: TextCache,
    resolved: dict[str, Any],
) -> None:
    config = {**resolved, "step": step}
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}
    extra = {ckpt.RAW_WEIGHTS: ckpt.state_dict_bytes(model), ckpt.STATE: ckpt.state_bytes(state)}
    ckpt.save_model_folder(run / "checkpoints" / f"step_{step:07d}", ema, texts, config, extra)
    ckpt.save_model_folder(run / "model", ema, texts, config)


def all_reduce_mean(metrics: dict[str, float], world: int) -> dict[str, float]:
    if world <= 1:
        return metrics
    names = sorted(k for k in metrics if k != "step")
    t = torch.tensor([metrics[k] for k in names], dtype=torch.float64)
    dist.all_reduce(t)
    return {"step": metrics["step"], **{k: float(v) / world for k, v in zip(names, t, strict=True)}}


def truncate_metrics(path: Path, step: int) -> None:
    """Drop records after ``step`` (logged by a run that stopped before its next checkpoint)."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text("utf-8").splitlines() if line and json.loads(line)["step"] <= step]
    atomic_write_text(path, "".join(line + "\n" for line in kept))


def append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


def tensorboard_writer(run: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional
        return None
    return SummaryWriter(str(run / "tensorboard"))


def progress_bar(start: int, total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    tqdm: Any = importlib.import_module("tqdm").tqdm
    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
