"""The learned ranking heads: the chance that a sampled candidate succeeds when executed.

The denoiser's own ranking score (:mod:`comok.policy.sampler`, ``"renoise"``) says how near a
candidate lies to a mode of the learned distribution, which is not whether it works: a grasp a few
millimetres into a mug's wall sits as near a mode as one that clears it. A ranking head is a small
classifier on the frozen network's pose states, trained on the network's own candidates of
training scenes, each executed in its world and checked (:mod:`comok.policy.ranker_train`); it
ranks a scene's candidates by the predicted chance of success. The policy network itself is
unchanged. A :class:`Ranker` holds one or more heads, each fit on its own tasks (tasks may share
one head); a task without a head keeps the sampler's score.

What a head reads: the pose states of the reverse process's *last step*, which the sampler
computes anyway, so that ranking costs no network call of its own. That step's input is the step
before's clean estimate with fresh noise at the last level ``s_K`` (``eta = 1``), and its output is
the candidate; a head is fit on the states of its labelled candidates re-noised at ``s_K`` with
seeded noise (the same convention, :func:`comok.policy.diffusion.add_noise`), read at ``s_K``.
``s_K = s_min^((K - 1) / K)`` for the ``K = read_steps`` of the head's config (the sampler's
default 8: 0.0043 against ``s_min = 0.002``, about 2 mm and 0.8 deg of noise). A sampling with
another step count ends at another level; there the head's states are computed in one extra
network call on the candidates re-noised at the head's own level, as in the fit.

Features ``(B, N, F)`` of candidates ``T (B, N, L, 4, 4)`` (normalised scene units): per stage
``s < s_max`` the mean and the maximum of its real slots' states, zeros for a stage the chain does
not have; with ``moved``, what lies around each held object where the candidate's frames move it
(:func:`moved_summary`); ``F = 2 s_max width`` (+ the summary).

Head: ``LayerNorm(F) -> Linear(F, hidden) -> GELU -> Dropout -> Linear(hidden, 1)``, a logit.
Fit by :func:`fit_head` on the features of the labelled candidates (computed once, the network
frozen) with AdamW and the binary cross-entropy, on all but ``val_share`` of the labelled scenes;
the rest measure it (ranked top-k success against the renoise order).

Files in the model folder beside ``model.safetensors``: ``ranker.safetensors`` (the heads, keys
``<i>.<parameter>``) and ``ranker.json`` (per head its config, tasks and the fit's figures; the
SHA-256 of the ``model.safetensors`` they read, so heads cannot be used with other network
weights).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors
from torch import nn

from comok.errors import ComokError, InvalidInputError
from comok.fileio import atomic_write_bytes, atomic_write_text
from comok.policy.diffusion import add_noise
from comok.policy.model import ComokPolicy, SceneMemory
from comok.policy.moved import FEATURES, held_stage_slots, moved_features

RANKER_CONFIG, RANKER_WEIGHTS = "ranker.json", "ranker.safetensors"
FORMAT = "comok.ranker/2"


class RankerError(ComokError):
    """A ranking head's files are missing, corrupt, or were fit on other network weights."""


@dataclass(frozen=True)
class RankerConfig:
    """Attributes: hidden width and dropout of the head; the fit's steps, batch, learning rate,
    weight decay and seed; val_share: the share of labelled scenes held back to measure it;
    top_k: the k of the reported top-k success; moved: also read what lies around each held
    object where the candidate's frames move it; read_steps: the sampler step count whose last
    step's states the head reads (module docstring)."""

    hidden: int = 128
    dropout: float = 0.1
    steps: int = 3000
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.05
    seed: int = 0
    val_share: float = 0.15
    top_k: int = 6
    moved: bool = True
    read_steps: int = 8

    def __post_init__(self) -> None:
        for key in ("hidden", "steps", "batch", "top_k"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 1:
                raise InvalidInputError(f"ranker.{key}", f"must be an integer >= 1, got {value!r}")
        if not isinstance(self.read_steps, int) or self.read_steps < 2:
            raise InvalidInputError("ranker.read_steps", f"must be an integer >= 2, got {self.read_steps!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise InvalidInputError("ranker.dropout", f"must be in [0, 1), got {self.dropout!r}")
        if not 0.0 <= self.val_share < 1.0:
            raise InvalidInputError("ranker.val_share", f"must be in [0, 1), got {self.val_share!r}")
        if not self.lr > 0 or self.weight_decay < 0:
            raise InvalidInputError(
                "ranker.lr", f"lr must be > 0 and weight_decay >= 0, got {self.lr!r}, {self.weight_decay!r}"
            )


class RankingHead(nn.Module):
    """Features ``(..., F)`` -> success logits ``(...)`` (module docstring)."""

    def __init__(self, features: int, cfg: RankerConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(features),
            nn.Linear(features, cfg.hidden),
            nn.GELU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, 1),
        )

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(f)[..., 0]
        return out


@dataclass
class Head:
    """One fitted head: the tasks it scores, its config and the figures of its fit."""

    net: RankingHead
    tasks: tuple[str, ...]
    cfg: RankerConfig
    figures: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LastStep:
    """The sampler's last reverse step: its level ``s_K`` and the pose states ``(B, N, L', width)``
    it read at its input (:meth:`ComokPolicy.estimate_states`)."""

    level: float
    states: torch.Tensor


@dataclass
class Ranker:
    """A model's ranking heads (each task at most one) and the weights digest they were fit on."""

    heads: list[Head]
    weights_digest: str

    @property
    def tasks(self) -> tuple[str, ...]:
        """Every task some head scores, sorted."""
        return tuple(sorted(t for h in self.heads for t in h.tasks))

    @property
    def moved(self) -> bool:
        """Whether some head reads the held objects (the scene is encoded with them)."""
        return any(h.cfg.moved for h in self.heads)

    def head_of(self, task: str) -> Head | None:
        """The head that scores ``task``, None if none does."""
        return next((h for h in self.heads if task in h.tasks), None)

    def with_head(self, head: Head) -> tuple[Ranker, list[tuple[str, ...]]]:
        """This ranker with ``head`` added, and the task sets of the heads it replaces (those
        sharing a task with it: a task has one head)."""
        dropped = [h for h in self.heads if set(h.tasks) & set(head.tasks)]
        kept = [h for h in self.heads if h not in dropped]
        return Ranker([*kept, head], self.weights_digest), [h.tasks for h in dropped]

    def scores(
        self,
        model: ComokPolicy,
        memory: SceneMemory,
        T: torch.Tensor,
        tasks: list[str],
        last: LastStep | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Success logits ``(B, N)`` of candidates ``T (B, N, L, 4, 4)`` in the scenes of ``memory``
        (full layout or compacted to its real slots, as the sampler gives them) whose tasks are
        ``tasks`` (one per scene); zeros for scenes of a task no head scores. ``last``: the
        sampler's last step, whose states a head reads where its level is the head's (else the
        states come from one network call at the head's level, noise from ``generator``)."""
        B, N = T.shape[:2]
        out = torch.zeros(B, N, dtype=T.dtype)
        for head in self.heads:
            rows = torch.tensor([t in head.tasks for t in tasks], dtype=torch.bool)
            if not rows.any():
                continue
            head.net.eval()
            f = candidate_features(model, memory, T, head.cfg, last, generator)
            out = torch.where(rows[:, None], head.net(f), out)
        return out


def feature_size(model: ComokPolicy, moved: bool) -> int:
    cfg = model.cfg
    return 2 * cfg.s_max * cfg.width + (cfg.s_max * cfg.k_max * 3 * FEATURES if moved else 0)


def read_level(model: ComokPolicy, read_steps: int) -> float:
    """``s_K``: the level of the last of ``read_steps`` sampler steps (module docstring)."""
    return float(model.schedule.sampling_levels(read_steps)[-2])


def read_states(
    model: ComokPolicy,
    memory: SceneMemory,
    T: torch.Tensor,
    level: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The pose states ``(B, N, L', width)`` a head reads for candidates ``T (B, N, L', 4, 4)`` when
    the sampler's last step did not give them: ``T`` re-noised at ``level`` and read there. The
    noise is drawn for the whole layout and taken at ``memory``'s slots, so a candidate gets the
    same noise in the full layout and in the sampler's compacted one."""
    B, N = T.shape[:2]
    n = torch.randn(B, N, model.cfg.num_pose_tokens, 6, generator=generator, dtype=T.dtype)
    n = n[:, :, memory.layout_slots()]
    s = torch.full(T.shape[:2], level, dtype=T.dtype)
    noisy, _ = add_noise(T, s[..., None].expand(T.shape[:3]), model.schedule, n=n)
    return model.pose_states(memory, model.into_seen(memory, noisy), s)


def candidate_features(
    model: ComokPolicy,
    memory: SceneMemory,
    T: torch.Tensor,
    cfg: RankerConfig,
    last: LastStep | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Features ``(B, N, F)`` of candidates ``T (B, N, L', 4, 4)`` (module docstring); ``memory``
    is the scene memory whose pose slots ``T`` fills (the full layout, or the sampler's compacted
    memory of real slots), with its held objects (``encode(x, moved=True)``) when ``cfg.moved``;
    the states of ``last`` where its level is the head's, else :func:`read_states`."""
    level = read_level(model, cfg.read_steps)
    if last is not None and math.isclose(last.level, level, rel_tol=1e-4):
        h = last.states
    else:
        h = read_states(model, memory, T, level, generator)
    slots = memory.layout_slots()
    stage = model.slot_stage[slots]  # (L',)
    parts = []
    for st in range(model.cfg.s_max):
        mine = (memory.pose_valid & (stage == st)[None])[:, None, :, None]  # (B, 1, L', 1)
        count = mine.sum(2)
        parts.append((h * mine).sum(2) / count.clamp(min=1))
        top = torch.where(mine, h, torch.finfo(h.dtype).min).amax(2)
        parts.append(torch.where(count > 0, top, 0.0))
    if cfg.moved:
        parts.append(moved_summary(model, memory, model.into_seen(memory, T), slots))
    return torch.cat(parts, -1)


def moved_summary(model: ComokPolicy, memory: SceneMemory, T_seen: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """``(B, N, S K 3 FEATURES)`` of candidates ``T_seen (B, N, L', 4, 4)`` seen in the scene's
    frame (``model.into_seen``) at the layout slots ``slots (L',)``: per held-object stage and
    frame, the mean, minimum and maximum over the object's anchors of what each reads where the
    frame moves it (:func:`comok.policy.moved.moved_features`); zeros for gripper stages, absent
    frames and scenes without the stage."""
    if memory.moved is None:
        raise InvalidInputError("memory", "has no held objects", "encode the scene with encode(x, moved=True)")
    cfg = model.cfg
    B, N = T_seen.shape[:2]
    out = T_seen.new_zeros(B, N, cfg.s_max, cfg.k_max, 3, FEATURES)
    frame_of = (slots % (1 + cfg.k_max)) - 1
    for s, cloud, aff, frames in held_stage_slots(memory.moved, slots, cfg.k_max):
        f = moved_features(cloud, memory.moved.anchors[:, s], T_seen[:, :, aff], T_seen[:, :, frames], cfg.moved_radius)
        mask = memory.moved.anchor_mask[:, s][:, None, None, :, None]  # (B, 1, 1, M, 1)
        real = mask.any(-2, keepdim=True) & memory.pose_valid[:, None, frames, None, None]  # (B, 1, K', 1, 1)
        mean = (f * mask).sum(-2) / mask.sum(-2).clamp(min=1)
        low = f.masked_fill(~mask, torch.inf).amin(-2)
        high = f.masked_fill(~mask, -torch.inf).amax(-2)
        both = torch.stack((mean, low, high), -2)  # (B, N, K', 3, FEATURES)
        out[:, :, s, frame_of[frames]] = torch.where(real, both, 0.0)
    return out.flatten(2)


def weights_digest(folder: Path) -> str:
    """SHA-256 of a model folder's ``model.safetensors``."""
    from comok.policy.checkpoint import WEIGHTS

    return hashlib.sha256((folder / WEIGHTS).read_bytes()).hexdigest()


def save_ranker(folder: Path, ranker: Ranker) -> None:
    """Write ``ranker.safetensors`` then ``ranker.json`` into a model folder, each atomically."""
    state = {
        f"{i}.{k}": v.detach().contiguous().cpu()
        for i, head in enumerate(ranker.heads)
        for k, v in head.net.state_dict().items()
    }
    atomic_write_bytes(folder / RANKER_WEIGHTS, save_safetensors(state))
    doc = {
        "format": FORMAT,
        "heads": [{"ranker": asdict(h.cfg), "tasks": list(h.tasks), "figures": h.figures} for h in ranker.heads],
        "weights_sha256": ranker.weights_digest,
    }
    atomic_write_text(folder / RANKER_CONFIG, json.dumps(doc, indent=2, sort_keys=True) + "\n")


def load_ranker(folder: Path, model: ComokPolicy) -> Ranker | None:
    """The model folder's ranking heads, None when it has none; a :class:`RankerError` naming the
    file and the fix when it is corrupt, of another format, or was fit on other network weights."""
    path = folder / RANKER_CONFIG
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text("utf-8"))
        if doc.get("format") != FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT!r}")
        digest = str(doc["weights_sha256"])
        weights = load_safetensors((folder / RANKER_WEIGHTS).read_bytes())
        heads = []
        for i, entry in enumerate(doc["heads"]):
            cfg = RankerConfig(**entry["ranker"])
            net = RankingHead(feature_size(model, cfg.moved), cfg)
            net.load_state_dict({k[len(f"{i}.") :]: v for k, v in weights.items() if k.startswith(f"{i}.")})
            heads.append(Head(net.eval(), tuple(entry["tasks"]), cfg, entry.get("figures", {})))
        tasks = [t for h in heads for t in h.tasks]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"a task has two heads ({sorted(tasks)})")
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, SafetensorError, ComokError) as exc:
        raise RankerError(
            f"{path}: unreadable ranking head ({exc}); fit it again with `comok ranker fit`, or delete "
            "ranker.json and ranker.safetensors to rank by the sampler alone"
        ) from exc
    if digest != weights_digest(folder):
        raise RankerError(
            f"{path}: the ranking head was fit on other network weights; fit it again with "
            "`comok ranker fit`, or delete ranker.json and ranker.safetensors to rank by the sampler alone"
        )
    return Ranker(heads, digest)


def top_k_success(logits: torch.Tensor, ok: torch.Tensor, k: int) -> float:
    """Mean success of the ``k`` best-scored candidates per scene; ``logits``, ``ok`` ``(S, N)``."""
    top = torch.argsort(logits, dim=1, descending=True)[:, :k]
    return float(ok.gather(1, top).float().mean())


def fit_head(
    features: torch.Tensor,
    ok: torch.Tensor,
    train: torch.Tensor,
    cfg: RankerConfig,
    progress: bool = True,
) -> RankingHead:
    """Fit a head on the candidates ``features (S, N, F)`` / ``ok (S, N)`` of the scenes ``train``
    (indices); the binary cross-entropy, AdamW with a cosine learning rate, seed ``cfg.seed``."""
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    head = RankingHead(features.shape[-1], cfg)
    x, y = features[train].flatten(0, 1), ok[train].flatten(0, 1).float()
    if len(x) == 0:
        raise InvalidInputError(
            "labels", "no labelled candidates to fit on", "label more scenes with `comok ranker label`"
        )
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    head.train()
    for step in tqdm(range(cfg.steps), desc="fit ranker", disable=not progress):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        pick = torch.randint(len(x), (min(cfg.batch, len(x)),), generator=gen)
        loss = nn.functional.binary_cross_entropy_with_logits(head(x[pick]), y[pick])
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    head.eval()
    return head
