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
free space reads nothing). Two encoders (``PolicyConfig.patch_encoder``) turn the ``A`` patches
into one term of the pose token:

- ``"moments"`` (default): per anchor, with ``u`` a point's offset from its anchor in units of
  ``patch_offset`` (``|u| <= 1``), the nearest point's ``u`` and ``|u|`` (``0`` and ``1`` when none
  is in reach), the share of the ``patch_points`` within reach, the mean ``u`` and the six entries
  of the mean ``u u^T``: where the nearest surface is, how much of it there is, where it lies and
  how it runs (a wall's second moment is flat across its normal). ``14 A`` numbers, then a
  two-layer MLP. It costs a few multiplications per point, so the sampler can afford it for every
  pose at every step.
- ``"pointnet"``: a shared two-layer PointNet over each point's position in the pose's frame and
  its anchor's one-hot code, max over an anchor's points, then a linear layer: more general, and
  an order of magnitude dearer (a 32-candidate, 6-slot sampling step pays the MLP on 12288 points).

Either way the last layer starts at zero, so a model trained without patches can switch them on
and compute the same function at its first step (:data:`comok.policy.config.EXTENSIONS`).

Shapes: points ``(B, P, 3)``, valid ``(B, P)``, poses ``(B, N, L, 4, 4)`` -> ``(B, N, L, W)``.

The nearest points are found exactly either way: on the CPU by a k-d tree per scene (SciPy's,
when installed; built once per scene by :class:`CloudIndex` and reused by every sampling step),
elsewhere by ``topk`` over all distances. The choice of points is not differentiated.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from torch import nn

ANCHORS = ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
"""Anchor directions in the pose's frame, in units of ``patch_offset``: origin, +y, -y, -z."""

HIDDEN = 64
"""Width of the patch PointNet."""

MOMENTS = 14
"""Numbers per anchor of the ``"moments"`` encoder: nearest u (3), |u| (1), share (1), mean u (3), mean u u^T (6)."""


@functools.cache
def _kd_tree() -> Any:
    """SciPy's ``cKDTree``, or None without SciPy (the sim extra's). Imported on first use, so
    that loading the network's config or a model without patches does not import SciPy."""
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy is installed with the sim extra
        return None
    return cKDTree


class CloudIndex:
    """A batch of clouds ``points (B, P, 3)`` with ``valid (B, P)``, ready for nearest-point
    queries (:meth:`nearest_within`). ``tree``: build a k-d tree per scene where that applies
    (CPU, SciPy installed); otherwise queries take ``topk`` over all distances."""

    def __init__(self, points: torch.Tensor, valid: torch.Tensor, tree: bool = True) -> None:
        self.points, self.valid = points, valid
        self.trees: list[tuple[Any, np.ndarray]] | None = None
        kd_tree = _kd_tree() if tree and points.device.type == "cpu" else None
        if kd_tree is not None:
            p_all, ok_all = points.detach().numpy().astype(np.float64), valid.numpy()
            self.trees = []
            for b in range(points.shape[0]):
                keep = np.flatnonzero(ok_all[b])
                # split at box midpoints instead of medians, nodes not shrunk: half the build time, queries as fast
                built = kd_tree(p_all[b, keep], balanced_tree=False, compact_nodes=False) if len(keep) else None
                self.trees.append((built, keep))

    @functools.cached_property
    def homogeneous(self) -> torch.Tensor:
        """``(B, P + 1, 4)``: the points as ``[p, 1]``, then a zero row (index ``P``), where
        :func:`anchor_lookup` points the neighbours out of reach."""
        B, P, _ = self.points.shape
        out = self.points.new_zeros(B, P + 1, 4)
        out[:, :P, :3] = self.points
        out[:, :P, 3] = 1.0
        return out

    def nearest_within(self, queries: torch.Tensor, k: int, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices ``(B, Q, k)`` into the points of the ``k`` valid points nearest to each of
        ``queries (B, Q, 3)``, nearest first, and whether each lies within ``radius`` (entries
        that do not are placeholders, index 0). Both paths give the same neighbours up to ties
        in distance."""
        if self.trees is None:
            d2 = torch.cdist(queries, self.points).square()  # (B, Q, P)
            d2 = d2.masked_fill(~self.valid[:, None, :], float("inf"))
            near_d2, idx = torch.topk(d2, k, dim=-1, largest=False)
            within = near_d2 <= radius**2  # inf (invalid points) is never within
            return torch.where(within, idx, 0), within
        B, Q = queries.shape[:2]
        picks = np.zeros((B, Q, k), np.int64)
        found = np.zeros((B, Q, k), bool)
        q_all = queries.detach().numpy().astype(np.float64)
        for b, (tree, keep) in enumerate(self.trees):
            if tree is None:
                continue
            # the bound is inclusive of radius, like the dense path's <=
            dist, j = tree.query(q_all[b], k=k, distance_upper_bound=np.nextafter(radius, np.inf))
            dist, j = dist.reshape(Q, k), j.reshape(Q, k)
            found[b] = np.isfinite(dist)
            picks[b] = np.where(found[b], keep[np.minimum(j, len(keep) - 1)], 0)
        return torch.from_numpy(picks), torch.from_numpy(found)


def anchor_lookup(
    cloud: CloudIndex, T: torch.Tensor, anchors: torch.Tensor, k: int, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` valid points nearest to each anchor's world position ``t + R a_i``, nearest
    first: indices ``(B, Q, k)`` into :attr:`CloudIndex.homogeneous` (``P``, its zero row, where
    the point lies farther than ``radius``) and which are within it ``(B, Q, k)``; ``Q = N L A``
    for poses ``T (B, N, L, 4, 4)`` and ``anchors (A, 3)`` in the pose's frame. The part of a
    patch that searches the cloud (a k-d tree on the CPU)."""
    B = T.shape[0]
    P = cloud.points.shape[1]
    R, t = T[..., :3, :3], T[..., :3, 3]
    world = t[..., None, :] + (R @ anchors.T).transpose(-1, -2)  # (B, N, L, A, 3)
    idx, within = cloud.nearest_within(world.reshape(B, -1, 3), min(k, P), radius)
    return torch.where(within, idx, P), within


def gather_patches(
    cloud: CloudIndex, T: torch.Tensor, anchors: torch.Tensor, k: int, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest points to each pose's anchors, in the pose's frame.

    Args:
        cloud: the scenes' points; T: ``(B, N, L, 4, 4)`` poses; anchors: ``(A, 3)`` in the pose's frame.
        k: points per anchor; radius: points farther than this from their anchor are masked.

    Returns:
        ``local (B, N, L, A, k, 3)``: ``R^T (p - t)``; ``mask (B, N, L, A, k)`` bool.
    """
    return local_patches(cloud.homogeneous, *anchor_lookup(cloud, T, anchors, k, radius), T)


def local_patches(
    points_h: torch.Tensor, idx: torch.Tensor, within: torch.Tensor, T: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`gather_patches` from :func:`anchor_lookup`'s ``idx`` and ``within`` into
    ``points_h`` (:attr:`CloudIndex.homogeneous`)."""
    B, N, L = T.shape[:3]
    k = idx.shape[-1]
    R, t = T[..., :3, :3], T[..., :3, 3]
    picked = torch.gather(points_h, 1, idx.reshape(B, -1, 1).expand(-1, -1, 4))[..., :3]
    local = (picked.reshape(B, N, L, -1, 3) - t[..., None, :]) @ R  # rows (p - t)^T R = (R^T (p - t))^T
    return local.view(B, N, L, -1, k, 3), within.view(B, N, L, -1, k)


MOMENT_ENTRIES = (12, 13, 14, 0, 1, 2, 5, 6, 10)
"""Where :func:`moments_of` finds the sums it reads in the flattened ``4 x 4`` moment matrix
``[[sum u u^T, sum u], [sum u^T, n]]``: ``sum u`` (row 3), then the upper triangle of ``sum u u^T``
(xx, xy, xz, yy, yz, zz)."""


def patch_moments(cloud: CloudIndex, T: torch.Tensor, anchors: torch.Tensor, k: int, offset: float) -> torch.Tensor:
    """The ``"moments"`` encoder's numbers ``(B, N, L, A, MOMENTS)`` of poses ``T (B, N, L, 4, 4)``
    (module docstring): per anchor ``a_i`` (``anchors (A, 3)``, in the pose's frame) the ``k``
    points nearest to its world position ``t + R a_i`` (:func:`anchor_lookup`) within ``offset``,
    as ``u = (R^T (p - t) - a_i) / offset``."""
    idx, _ = anchor_lookup(cloud, T, anchors, k, offset)
    return moments_of(cloud.homogeneous, idx, T, anchors, offset)


def moments_of(
    points_h: torch.Tensor, idx: torch.Tensor, T: torch.Tensor, anchors: torch.Tensor, offset: float
) -> torch.Tensor:
    """:func:`patch_moments` from :func:`anchor_lookup`'s ``idx`` into ``points_h``
    (:attr:`CloudIndex.homogeneous`).

    Computed with matrix products, which on a CPU cost a fraction of elementwise operations on
    ``(..., 3)`` tensors: each point enters homogeneous, ``[p, 1]`` (a point out of reach as the
    zero row), and ``[u, 1] = [p, 1] G`` with ``G = [[R, 0], [-(t^T R + a_i^T), offset]] /
    offset``; then one product ``U^T U`` per anchor holds every sum, ``[[sum u u^T, sum u], [sum
    u^T, n]]`` over the points in reach."""
    B, N, L = T.shape[:3]
    A = anchors.shape[0]
    k = idx.shape[-1]
    R, t = T[..., :3, :3], T[..., :3, 3]
    p1 = torch.gather(points_h, 1, idx.reshape(B, -1, 1).expand(-1, -1, 4))  # (B, Q k, 4)
    G = T.new_zeros(B, N, L, A, 4, 4)
    G[..., :3, :3] = (R / offset)[..., None, :, :]
    G[..., 3, :3] = -((t[..., None, :] @ R) + anchors) / offset
    G[..., 3, 3] = 1.0
    U = p1.view(-1, k, 4) @ G.view(-1, 4, 4)  # (B N L A, k, 4): [u, 1] nearest first, zero rows out of reach
    sums = (U.transpose(-1, -2) @ U).flatten(-2)  # (B N L A, 16)
    n = sums[:, 15:]
    nearest, reach = U[:, 0, :3], U[:, 0, 3:]  # the nearest is in reach, or no point is
    dist = torch.where(reach > 0, nearest.norm(dim=-1, keepdim=True), 1.0)
    means = sums[:, MOMENT_ENTRIES] / n.clamp(min=1.0)  # an empty patch's sums are 0, and stay 0
    return torch.cat((nearest, dist, n / k, means), dim=-1).view(B, N, L, A, MOMENTS)


class PosePatchEncoder(nn.Module):
    """Each pose's anchor patches -> one ``(B, N, L, W)`` term of its token (module docstring)."""

    anchors: torch.Tensor

    def __init__(self, width: int, points: int, offset: float, encoder: str = "moments") -> None:
        super().__init__()
        self.points, self.offset = points, offset
        self.register_buffer("anchors", torch.tensor(ANCHORS) * offset, persistent=False)
        A = len(ANCHORS)
        self.point_net: nn.Sequential | None = None
        self.moments_in: nn.Sequential | None = None
        if encoder == "pointnet":
            self.point_net = nn.Sequential(nn.Linear(3 + A, HIDDEN), nn.GELU(), nn.Linear(HIDDEN, HIDDEN), nn.GELU())
            self.out = nn.Linear(A * HIDDEN, width)
        else:
            self.moments_in = nn.Sequential(nn.Linear(A * MOMENTS, width), nn.GELU())
            self.out = nn.Linear(width, width)
        nn.init.zeros_(self.out.weight)  # zero start: a warm start computes the same function
        nn.init.zeros_(self.out.bias)

    def forward(self, cloud: CloudIndex, T: torch.Tensor) -> torch.Tensor:
        return self.project(self.inputs(cloud.homogeneous, *self.lookup(cloud, T), T))

    def lookup(self, cloud: CloudIndex, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`anchor_lookup` of poses ``T`` with this encoder's anchors, points and reach."""
        return anchor_lookup(cloud, T, self.anchors, self.points, self.offset)

    def inputs(self, points_h: torch.Tensor, idx: torch.Tensor, within: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
        """``(B, N, L, F)``: what the patches found by :meth:`lookup` give before the learned
        projection, the moments or the PointNet's per-anchor maxima."""
        if self.moments_in is not None:
            return moments_of(points_h, idx, T, self.anchors, self.offset).flatten(-2)
        assert self.point_net is not None
        local, mask = local_patches(points_h, idx, within, T)
        A = mask.shape[-2]
        code = torch.eye(A, dtype=local.dtype, device=local.device)[:, None, :].expand(*local.shape[:-1], A)
        per_point = self.point_net(torch.cat((local / self.offset, code), dim=-1))
        # max over an anchor's points; the GELU output is > -0.17, so a masked point (-1) never
        # wins over a real one, and an anchor with no point within reach reads zero
        per_anchor = per_point.masked_fill(~mask[..., None], -1.0).amax(dim=-2)
        return torch.where(mask.any(-1, keepdim=True), per_anchor, torch.zeros_like(per_anchor)).flatten(-2)

    def project(self, inputs: torch.Tensor) -> torch.Tensor:
        """:meth:`inputs` ``(B, N, L, F)`` -> the pose-token term ``(B, N, L, W)``."""
        feats = inputs if self.moments_in is None else self.moments_in(inputs)
        out: torch.Tensor = self.out(feats)
        return out
