"""Training, evaluation and loading of the region-grounding network (:mod:`comok.policy.grounding`).

Training draws batches like the policy trainer (:class:`~comok.policy.trainer.StepSampler`: the
batch of step ``s`` depends on the seed and ``s`` only, with the datasets' augmentation), uses the
policy trainer's :class:`~comok.policy.trainer.TrainConfig` knobs (steps, batch size, AdamW, warm-up
+ cosine, clipping, checkpoint and log intervals, seed) and writes::

    OUT/model/            config.json ("format": "comok.grounding/1"), model.safetensors, text_cache.safetensors
    OUT/checkpoint/       the latest training state (weights + state.pt), for --resume
    OUT/metrics.jsonl     loss per log interval

Evaluation: the mean IoU of the thresholded masks (``p > 0.5``) per task and role over held-out
samples, without augmentation.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from comok.data import schema as keys
from comok.data.loader import ComokDataset, LoaderConfig, collate
from comok.errors import InvalidInputError
from comok.fileio import atomic_write_bytes, atomic_write_text
from comok.policy import checkpoint as ckpt
from comok.policy.grounding import (
    ROLES,
    GroundingConfig,
    GroundingNet,
    encode_queries,
    grounding_loss,
    iou,
    queries_from_batch,
)
from comok.policy.text import TextCache
from comok.policy.trainer import StepDataset, StepSampler, TrainConfig, dataset_texts, lr_factor

FORMAT = "comok.grounding/1"
DEFAULT_GROUNDING = Path(__file__).parent / "default_grounding"
"""The shipped grounding model folder."""
DEFAULT_TRAIN = TrainConfig(steps=1500, batch_size=8, lr=2e-3, warmup=100, checkpoint_every=250, workers=0)


def _loader(dataset: ComokDataset, tc: TrainConfig, start: int) -> torch.utils.data.DataLoader[Any]:
    sampler = StepSampler(dataset.sample_weights().tolist(), tc.batch_size, tc.seed, start, tc.steps, 0)
    return torch.utils.data.DataLoader(
        StepDataset(dataset), batch_sampler=sampler, num_workers=tc.workers, collate_fn=collate
    )


def train_grounding(
    data: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    net_cfg: GroundingConfig | None = None,
    train_cfg: TrainConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    texts: TextCache | None = None,
    max_steps: int | None = None,
) -> Path:
    """Train (or, with ``resume``, continue) a grounding model in ``out``; returns ``out``.
    ``max_steps`` stops after that many steps of this call (checkpointed; the schedule is unchanged)."""
    run = Path(out)
    state_dir = run / "checkpoint"
    net_cfg, tc = net_cfg or GroundingConfig(), train_cfg or DEFAULT_TRAIN
    start = 0
    if resume:
        saved = ckpt.read_config(state_dir, FORMAT)
        net_cfg = GroundingConfig.from_dict(saved["grounding"])
        tc = TrainConfig(**saved["train"])
    elif (state_dir / ckpt.CONFIG).exists():
        raise InvalidInputError(str(run), "already holds a grounding checkpoint", "pass --resume or a new --out")
    dataset = ComokDataset(data, LoaderConfig(seed=tc.seed))
    if len(dataset) == 0:
        raise InvalidInputError(str(data), "no samples", "generate data with `comok generate`")
    texts = texts or (TextCache.load(state_dir / ckpt.TEXTS) if resume else TextCache())
    texts.add(dataset_texts(dataset))
    torch.manual_seed(tc.seed)
    net = GroundingNet(net_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc))
    if resume:
        ckpt.load_weights(net, state_dir / ckpt.WEIGHTS)
        state = ckpt.read_state(state_dir / ckpt.STATE)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"])
        start = int(state["step"])
    config = {"grounding": dataclasses.asdict(net_cfg), "train": dataclasses.asdict(tc), "data": _paths(data)}
    metrics = run / "metrics.jsonl"
    run.mkdir(parents=True, exist_ok=True)
    if start == 0 and metrics.exists():
        metrics.unlink()
    net.train()
    running, count = 0.0, 0
    bar = tqdm(_loader(dataset, tc, start), total=tc.steps - start, disable=not progress, desc="grounding")
    step = start
    for step, batch in enumerate(bar, start=start + 1):
        queries, target, qmask = queries_from_batch(batch)
        text, role = encode_queries(texts, queries, target.shape[1])
        loss = grounding_loss(net(batch[keys.POINTS], text, role), target, qmask)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        torch.nn.utils.clip_grad_norm_(net.parameters(), tc.grad_clip)
        opt.step()
        sched.step()
        running, count = running + float(loss.detach()), count + 1
        if step % tc.log_every == 0 or step == tc.steps:
            with metrics.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"step": step, "loss": running / count, "lr": sched.get_last_lr()[0]}) + "\n")
            bar.set_postfix(loss=f"{running / count:.3f}")
            running, count = 0.0, 0
        stop = max_steps is not None and step - start >= max_steps
        if step % tc.checkpoint_every == 0 or step == tc.steps or stop:
            state = {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step,
                     "rng": torch.get_rng_state()}  # fmt: skip
            ckpt.save_model_folder(state_dir, net, texts, {**config, "step": step},
                                   {ckpt.STATE: ckpt.state_bytes(state)}, fmt=FORMAT)  # fmt: skip
        if stop:
            break
    net.eval()
    ckpt.save_model_folder(run / "model", net, texts, {**config, "step": step}, fmt=FORMAT)
    return run


def _paths(data: Any) -> list[str]:
    return [str(p) for p in ([data] if isinstance(data, str | os.PathLike) else data)]


@dataclasses.dataclass
class LoadedGrounding:
    net: GroundingNet
    texts: TextCache
    config: dict[str, Any]


def load_grounding(folder: str | os.PathLike[str] | None = None) -> LoadedGrounding:
    """A grounding model folder (or a training output folder: its ``model/``); default: the shipped one."""
    path = Path(folder) if folder is not None else DEFAULT_GROUNDING
    if (path / "model" / ckpt.CONFIG).is_file():
        path = path / "model"
    config = ckpt.read_config(path, FORMAT)
    try:
        cfg = GroundingConfig.from_dict(config.get("grounding", {}))
    except InvalidInputError as exc:
        raise ckpt.CheckpointError(f"{path / ckpt.CONFIG}: {exc}") from exc
    net = GroundingNet(cfg)
    ckpt.load_weights(net, path / ckpt.WEIGHTS)
    net.eval()
    return LoadedGrounding(net, TextCache.load(path / ckpt.TEXTS), config)


@torch.no_grad()
def evaluate_grounding(
    model: LoadedGrounding,
    data: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    split: str = "heldout",
    per_task: int = 50,
    threshold: float = 0.5,
) -> dict[str, dict[str, float]]:
    """Mean IoU per task and role (and ``"all"``) over up to ``per_task`` samples of ``split``."""
    dataset = ComokDataset(data, LoaderConfig(splits=(split,), augment=None))
    by_task: dict[str, list[int]] = {}
    for i in range(len(dataset)):
        by_task.setdefault(dataset.meta(i)["task"], []).append(i)
    out: dict[str, dict[str, float]] = {}
    scores: dict[str, list[float]] = {}
    for task, indices in sorted(by_task.items()):
        for start in range(0, min(per_task, len(indices)), 8):
            batch = collate([dataset[i] for i in indices[start : min(start + 8, per_task)]])
            queries, target, _ = queries_from_batch(batch)
            text, role = encode_queries(model.texts, queries, target.shape[1])
            pred = model.net(batch[keys.POINTS], text, role).sigmoid() > threshold
            values = iou(pred, target)
            for b, q in enumerate(queries):
                for j, (_, r) in enumerate(q):
                    scores.setdefault(f"{task}/{ROLES[r]}", []).append(float(values[b, j]))
        out[task] = {ROLES[r]: _mean(scores.get(f"{task}/{ROLES[r]}", [])) for r in range(len(ROLES))}
    every = [v for vs in scores.values() for v in vs]
    out["all"] = {"iou": _mean(every), "queries": float(len(every))}
    return out


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def write_grounding_report(results: dict[str, dict[str, float]], out: Path, meta: dict[str, Any]) -> None:
    lines = ["| task | o_manipulated IoU | o_env IoU |", "|---|---|---|"]
    for task, r in results.items():
        if task != "all":
            lines.append(f"| {task} | {_fmt(r['manipulated'])} | {_fmt(r['env'])} |")
    lines.append(f"| **all** | {_fmt(results['all']['iou'])} ({int(results['all']['queries'])} queries) | |")
    text = f"# Region grounding, {meta.get('split', 'heldout')} split\n\n{json.dumps(meta)}\n\n" + "\n".join(lines)
    atomic_write_text(out / "grounding.md", text + "\n")
    atomic_write_bytes(out / "grounding.json", json.dumps({**meta, "results": results}, indent=1).encode())


def _fmt(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.3f}"


@dataclasses.dataclass
class Grounder:
    """Predicted regions for a resampled cloud: per query ``(stage text, role)`` the mask
    ``p > threshold``, split into instances (:func:`~comok.policy.grounding.split_instances`,
    points within ``link`` [m])."""

    model: LoadedGrounding
    threshold: float = 0.5
    link: float = 0.02
    min_points: int = 20

    @torch.no_grad()
    def instances(self, points_norm: Any, scale: float, queries: Sequence[tuple[str, int]]) -> list[list[Any]]:
        """For each query, its instance masks ``(P,)`` (largest first; may be empty)."""
        from comok.policy.grounding import split_instances

        if not queries:
            return []
        text, role = encode_queries(self.model.texts, [list(queries)], len(queries))
        pts = torch.as_tensor(points_norm, dtype=torch.float32)[None]
        prob = self.model.net(pts, text, role).sigmoid()[0].numpy()
        metres = pts[0].numpy() * scale
        return [split_instances(metres, p > self.threshold, self.link, self.min_points) for p in prob]


def default_grounder(folder: str | os.PathLike[str] | None = None) -> Grounder | None:
    """A :class:`Grounder` on ``folder``, else on the shipped grounding model; None when neither exists."""
    if folder is None and not (DEFAULT_GROUNDING / ckpt.CONFIG).is_file():
        return None
    return Grounder(load_grounding(folder))
