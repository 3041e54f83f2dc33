"""Local point patches seen from each pose: what lies between a gripper's fingers, under a palm,
around a place frame.

The point tokens summarise the cloud in groups of ``group_size`` points around a few dozen centres;
that says where an object is, not whether a finger 3 mm to the left will touch its wall. A grasp's
validity is decided at the scale of single points, so every pose token also reads the raw points
next to it (:attr:`comok.policy.config.PolicyConfig.pose_patch`).

For a pose ``T = (R, t)`` (normalised scene units, in the frame the network sees the scene in) and
``A`` anchors ``a_i`` fixed in the pose's frame (:data:`ANCHORS` times ``patch_offset``: the origin,
both sides of the closing axis ``y`` where a gripper's pads are, and behind it along ``-z`` where
its palm is), the patch of anchor ``i`` is the ``patch_points`` cloud points nearest to its world
position ``t + R a_i``. Each point enters as its position in the pose's frame, ``R^T (p - t)``,
divided by ``patch_offset``, with the anchor's one-hot code; points farther than ``patch_offset``
from their anchor are masked out, so the patch is local whatever the cloud's density (an anchor in
free space reads nothing). A shared PointNet (two layers, max over the points) encodes each
anchor's patch; their concatenation is projected to the token width by a layer that starts at zero,
so a model trained without patches can switch them on and compute the same function at its first
step (:data:`comok.policy.config.EXTENSIONS`).

Shapes: points ``(B, P, 3)``, valid ``(B, P)``, poses ``(B, N, L, 4, 4)`` -> ``(B, N, L, W)``.

The nearest points are found exactly either way: on the CPU by a k-d tree per scene (SciPy's,
when installed: the queries then cost a few hundred distance evaluations each instead of one per
point), elsewhere by ``topk`` over all distances. The choice of points is not differentiated.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

try:  # the k-d tree is the sim extra's; without it the CPU takes the dense path
    from scipy.spatial import cKDTree
except ImportError:  # pragma: no cover - scipy is installed with the sim extra
    cKDTree = None

ANCHORS = ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
"""Anchor directions in the pose's frame, in units of ``patch_offset``: origin, +y, -y, -z."""

HIDDEN = 64
"""Width of the patch PointNet."""


def gather_patches(
    points: torch.Tensor, valid: torch.Tensor, T: torch.Tensor, anchors: torch.Tensor, k: int, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest points to each pose's anchors, in the pose's frame.

    Args:
        points: ``(B, P, 3)``; valid: ``(B, P)`` bool (others are never picked).
        T: ``(B, N, L, 4, 4)`` poses; anchors: ``(A, 3)`` in the pose's frame.
        k: points per anchor; radius: points farther than this from their anchor are masked.

    Returns:
        ``local (B, N, L, A, k, 3)``: ``R^T (p - t)``; ``mask (B, N, L, A, k)`` bool.
    """
    B, N, L = T.shape[:3]
    A = anchors.shape[0]
    R, t = T[..., :3, :3], T[..., :3, 3]
    world = t[..., None, :] + torch.einsum("bnlij,aj->bnlai", R, anchors)  # (B, N, L, A, 3)
    k = min(k, points.shape[1])
    idx, within = nearest_within(points, valid, world.reshape(B, N * L * A, 3), k, radius)  # (B, Q, k)
    picked = torch.gather(points, 1, idx.reshape(B, -1)[..., None].expand(-1, -1, 3)).reshape(B, N, L, A, k, 3)
    local = torch.einsum("bnlji,bnlakj->bnlaki", R, picked - t[..., None, None, :])
    return local, within.reshape(B, N, L, A, k)


def nearest_within(
    points: torch.Tensor, valid: torch.Tensor, queries: torch.Tensor, k: int, radius: float, tree: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``(B, Q, k)`` into ``points (B, P, 3)`` of the ``k`` valid points nearest to each
    of ``queries (B, Q, 3)``, nearest first, and whether each lies within ``radius`` (entries
    that do not are placeholders, index 0). ``tree``: use the k-d tree where it applies (CPU,
    SciPy installed); both paths give the same neighbours up to ties in distance."""
    if tree and cKDTree is not None and points.device.type == "cpu":
        return _nearest_tree(points, valid, queries, k, radius)
    d2 = torch.cdist(queries, points).square()  # (B, Q, P)
    d2 = d2.masked_fill(~valid[:, None, :], float("inf"))
    near_d2, idx = torch.topk(d2, k, dim=-1, largest=False)
    within = near_d2 <= radius**2  # inf (invalid points) is never within
    return torch.where(within, idx, 0), within


def _nearest_tree(
    points: torch.Tensor, valid: torch.Tensor, queries: torch.Tensor, k: int, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    B, Q = queries.shape[:2]
    idx = np.zeros((B, Q, k), np.int64)
    within = np.zeros((B, Q, k), bool)
    p_all, q_all, ok_all = (t.detach().cpu().numpy() for t in (points, queries, valid))
    for b in range(B):
        keep = np.flatnonzero(ok_all[b])
        if len(keep) == 0:
            continue
        # float64 distances, like cdist's on float64 input; the bound is inclusive of radius
        dist, j = cKDTree(p_all[b, keep].astype(np.float64)).query(
            q_all[b].astype(np.float64), k=k, distance_upper_bound=np.nextafter(radius, np.inf)
        )
        dist, j = dist.reshape(Q, k), j.reshape(Q, k)
        found = np.isfinite(dist)
        idx[b] = np.where(found, keep[np.minimum(j, len(keep) - 1)], 0)
        within[b] = found
    return torch.from_numpy(idx).to(points.device), torch.from_numpy(within).to(points.device)


class PosePatchEncoder(nn.Module):
    """PointNet over each pose's anchor patches (see the module docstring)."""

    anchors: torch.Tensor

    def __init__(self, width: int, points: int, offset: float) -> None:
        super().__init__()
        self.points, self.offset = points, offset
        self.register_buffer("anchors", torch.tensor(ANCHORS) * offset, persistent=False)
        A = len(ANCHORS)
        self.point_net = nn.Sequential(nn.Linear(3 + A, HIDDEN), nn.GELU(), nn.Linear(HIDDEN, HIDDEN), nn.GELU())
        self.out = nn.Linear(A * HIDDEN, width)
        nn.init.zeros_(self.out.weight)  # zero start: a warm start computes the same function
        nn.init.zeros_(self.out.bias)

    def forward(self, points: torch.Tensor, valid: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
        local, mask = gather_patches(points, valid, T, self.anchors, self.points, self.offset)
        A, k = mask.shape[-2:]
        code = torch.eye(A, dtype=local.dtype, device=local.device)[:, None, :].expand(A, k, A)
        feats = self.point_net(torch.cat((local / self.offset, code.expand(*local.shape[:-1], A)), dim=-1))
        # max over an anchor's points; the GELU output is > -0.17, so a masked point (-1) never wins
        # over a real one, and an anchor with no point within reach reads zero
        feats = feats.masked_fill(~mask[..., None], -1.0).amax(dim=-2)
        feats = torch.where(mask.any(-1, keepdim=True), feats, torch.zeros_like(feats))
        out: torch.Tensor = self.out(feats.flatten(-2))
        return out
