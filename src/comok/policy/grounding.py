"""Region grounding: which points of a cloud are a stage's ``o_manipulated`` and ``o_env``.

A small point-cloud segmentation network conditioned on text. Each *query* is a stage's sub-task
sentence with a role (0: o_manipulated, 1: o_env), e.g. ("hang the mug on the rack", env) -> the
rack's points. The cloud is grouped into ``groups`` FPS/kNN patches, each encoded by a PointNet
with a Fourier encoding of its centre and mixed by a transformer encoder; queries (the frozen
sentence embedding projected to the width, plus a role embedding) cross-attend to the patches.
Every point gets a feature from the inverse-distance interpolation of its 3 nearest patches and a
Fourier encoding of its own position; a query's logit for a point is their scaled dot product.

Training targets come from the datasets' instance labels (``manipulated_mask`` / ``env_mask``,
which the task worlds derive from the stage's instance names), with a per-point binary
cross-entropy plus a soft-Dice term per query (objects are small against the table).

Instances: a predicted mask may cover several objects of the same kind (two mugs); it is split
into connected components (points within ``link`` [m]) and each component large enough is a
separate region hypothesis (:func:`split_instances`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from comok.errors import InvalidInputError
from comok.policy.config import TEXT_DIM
from comok.policy.pointcloud import farthest_point_sampling, fourier_features

ROLES = ("manipulated", "env")


@dataclass(frozen=True)
class GroundingConfig:
    """Sizes of :class:`GroundingNet` (points in normalised scene units, as in the datasets)."""

    width: int = 96
    heads: int = 4
    layers: int = 2
    groups: int = 64
    group_size: int = 32
    group_scale: float = 0.1
    fourier_bands: int = 6

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or isinstance(value, bool) or value <= 0:
                raise InvalidInputError(f"grounding.{f.name}", f"must be a positive number, got {value!r}")
        if self.width % self.heads:
            raise InvalidInputError("grounding.width", f"{self.width} is not divisible by heads={self.heads}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GroundingConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InvalidInputError("grounding", f"unknown keys {sorted(unknown)}", f"valid keys: {sorted(names)}")
        return cls(**data)


class GroundingNet(nn.Module):
    """``(points (B, P, 3), text (B, Q, 384), role (B, Q)) -> logits (B, Q, P)``."""

    def __init__(self, cfg: GroundingConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or GroundingConfig()
        w = cfg.width
        fourier = 2 * 3 * cfg.fourier_bands
        self.local = nn.Sequential(nn.Linear(3, 32), nn.GELU(), nn.Linear(32, 64), nn.GELU())
        self.pooled = nn.Sequential(nn.Linear(128, w), nn.GELU(), nn.Linear(w, w))
        self.position = nn.Linear(fourier, w)
        layer = nn.TransformerEncoderLayer(w, cfg.heads, 4 * w, dropout=0.0, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.text = nn.Linear(TEXT_DIM, w)
        self.role = nn.Embedding(len(ROLES), w)
        self.cross = nn.MultiheadAttention(w, cfg.heads, batch_first=True)
        self.query_mlp = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, w), nn.GELU(), nn.Linear(w, w))
        self.point_mlp = nn.Sequential(nn.Linear(w + fourier, w), nn.GELU(), nn.Linear(w, w))
        self.bias = nn.Parameter(torch.zeros(()))

    def forward(self, points: torch.Tensor, text: torch.Tensor, role: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        B, P, _ = points.shape
        valid = torch.ones(B, P, dtype=torch.bool, device=points.device)
        with torch.no_grad():
            idx = farthest_point_sampling(points, valid, min(cfg.groups, P))
            centres = torch.gather(points, 1, idx[..., None].expand(-1, -1, 3))
            d_cp = torch.cdist(centres, points)  # (B, G, P)
            nb = d_cp.topk(min(cfg.group_size, P), dim=-1, largest=False).indices  # (B, G, k)
        G, k = nb.shape[1:]
        grouped = torch.gather(points, 1, nb.reshape(B, G * k, 1).expand(-1, -1, 3)).view(B, G, k, 3)
        h = self.local((grouped - centres[:, :, None]) / cfg.group_scale)
        tokens = self.pooled(torch.cat((h.amax(2), h.mean(2)), -1)) + self.position(
            fourier_features(centres, cfg.fourier_bands)
        )
        tokens = self.encoder(tokens)  # (B, G, w)
        q = self.text(text) + self.role(role)
        q = q + self.cross(q, tokens, tokens, need_weights=False)[0]
        q = q + self.query_mlp(q)  # (B, Q, w)
        # each point: inverse-distance blend of its 3 nearest patch features, plus its own position
        d3, i3 = d_cp.transpose(1, 2).topk(min(3, G), dim=-1, largest=False)  # (B, P, 3)
        wts = 1.0 / (d3 + 1e-3)
        wts = wts / wts.sum(-1, keepdim=True)
        near = torch.gather(tokens, 1, i3.reshape(B, -1, 1).expand(-1, -1, tokens.shape[-1]))
        near = (near.view(B, P, -1, tokens.shape[-1]) * wts[..., None]).sum(2)
        feats = self.point_mlp(torch.cat((near, fourier_features(points, cfg.fourier_bands)), -1))
        return torch.einsum("bqw,bpw->bqp", q, feats) / math.sqrt(q.shape[-1]) + self.bias


def grounding_loss(logits: torch.Tensor, target: torch.Tensor, query_mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy per point plus soft Dice per query, averaged over the real queries.

    Args:
        logits: ``(B, Q, P)``; target: ``(B, Q, P)`` bool; query_mask: ``(B, Q)`` bool.
    """
    t = target.to(logits.dtype)
    bce = nn.functional.binary_cross_entropy_with_logits(logits, t, reduction="none").mean(-1)
    p = logits.sigmoid()
    dice = 1 - (2 * (p * t).sum(-1) + 1) / (p.sum(-1) + t.sum(-1) + 1)
    w = query_mask.to(logits.dtype)
    return ((bce + dice) * w).sum() / w.sum().clamp(min=1.0)


def queries_from_batch(batch: dict[str, Any]) -> tuple[list[list[tuple[str, int]]], torch.Tensor, torch.Tensor]:
    """The training queries of a loader batch: per scene ``[(stage text, role), ...]`` for every
    stage region that has points, their target masks ``(B, Q, P)`` and the query mask ``(B, Q)``
    (``Q`` = the most queries of any scene)."""
    from comok.data import schema as keys

    man, env = batch[keys.MANIPULATED_MASK], batch[keys.ENV_MASK]
    B, S, P = man.shape
    per_scene: list[list[tuple[str, int]]] = []
    masks: list[list[torch.Tensor]] = []
    for b in range(B):
        q, m = [], []
        for s in range(S):
            text = batch[keys.STAGE_TEXTS][b][s]
            for role, region in enumerate((man[b, s], env[b, s])):
                if text and bool(region.any()):
                    q.append((text, role))
                    m.append(region)
        per_scene.append(q)
        masks.append(m)
    Q = max(1, max(len(q) for q in per_scene))
    target = torch.zeros(B, Q, P, dtype=torch.bool)
    query_mask = torch.zeros(B, Q, dtype=torch.bool)
    for b, m in enumerate(masks):
        for j, region in enumerate(m):
            target[b, j], query_mask[b, j] = region, True
    return per_scene, target, query_mask


def encode_queries(texts: Any, queries: list[list[tuple[str, int]]], Q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(text (B, Q, 384), role (B, Q))`` for per-scene query lists (padding: empty text, role 0)."""
    B = len(queries)
    flat = sorted({t for q in queries for t, _ in q})
    texts.add(flat)
    emb = torch.zeros(B, Q, TEXT_DIM)
    role = torch.zeros(B, Q, dtype=torch.long)
    for b, q in enumerate(queries):
        for j, (t, r) in enumerate(q):
            emb[b, j], role[b, j] = texts.table[t], r
    return emb, role


def iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Intersection over union of boolean masks ``(..., P)``; 1 where both are empty."""
    inter = (pred & target).sum(-1).float()
    union = (pred | target).sum(-1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(inter))


def split_instances(
    points: NDArray[np.floating[Any]], mask: NDArray[np.bool_], link: float = 0.02, min_points: int = 20
) -> list[NDArray[np.bool_]]:
    """The connected components of the masked points (``points (P, 3)`` [m], neighbours within
    ``link`` [m]), largest first, each as a mask ``(P,)``; components under ``min_points`` are dropped."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return []
    pts = np.asarray(points, np.float64)[idx]
    parent = np.arange(len(idx))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    # grid hashing: only points in neighbouring cells of size `link` can be linked
    cells: dict[tuple[int, int, int], list[int]] = {}
    keys_ = np.floor(pts / link).astype(np.int64)
    for i, key in enumerate(map(tuple, keys_)):
        cells.setdefault(key, []).append(i)
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
    for key, members in cells.items():
        near = [j for o in offsets for j in cells.get((key[0] + o[0], key[1] + o[1], key[2] + o[2]), [])]
        if not near:
            continue
        near_arr = np.asarray(near)
        for i in members:
            close = near_arr[np.linalg.norm(pts[near_arr] - pts[i], axis=1) <= link]
            ri = find(i)
            for j in close:
                rj = find(int(j))
                if rj != ri:
                    parent[rj] = ri
    roots = np.array([find(i) for i in range(len(idx))])
    out = []
    for r in np.unique(roots):
        members = idx[roots == r]
        if len(members) >= min_points:
            m = np.zeros(len(mask), bool)
            m[members] = True
            out.append(m)
    return sorted(out, key=lambda m: -int(m.sum()))
