"""Point-cloud tokenizer in pure PyTorch: farthest-point sampling, kNN grouping, a small PointNet per
group and a Fourier encoding of the group centres.

Tokens come from ``1 + R`` sources: the whole cloud (``groups_all`` tokens) and each of the ``R =
2 s_max`` stage regions, o_manipulated and o_env of every stage (``groups_per_region`` tokens each,
centres and neighbours taken only among that region's points). A region token carries a learned
embedding of its slot, so a stage's pose tokens can find its own regions; an empty region (a
gripper stage's o_manipulated, a padded stage) gives tokens that are masked out of attention.

Points outside ``point_mask`` (padding, invalid returns) take no part anywhere: they are never
centres or neighbours, so moving them changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from comok.geometry.so3 import so3_exp
from comok.policy.config import PolicyConfig


def fourier_features(x: torch.Tensor, bands: int) -> torch.Tensor:
    """``(..., D) -> (..., 2 * D * bands)``: sin/cos of ``x * pi * 2^k``, ``k = 0 .. bands-1``."""
    freqs = math.pi * 2.0 ** torch.arange(bands, dtype=x.dtype, device=x.device)
    angles = (x[..., None] * freqs).flatten(-2)
    return torch.cat((angles.sin(), angles.cos()), dim=-1)


def farthest_point_sampling(points: torch.Tensor, valid: torch.Tensor, m: int) -> torch.Tensor:
    """Indices ``(B, m)`` of greedy farthest-point sampling among the ``valid`` points.

    Args:
        points: ``(B, P, 3)``; valid: ``(B, P)`` bool.

    Deterministic: starts at the valid point farthest from the valid points' mean. Rows with fewer
    than ``m`` valid points repeat points; rows with none return index 0 (callers mask them).
    """
    x, y, z, dist, current = _fps_start(points, valid)
    if points.device.type == "cpu":
        # the same loop in NumPy, which has a fraction of torch's per-operation overhead on these
        # small rows (a 600-point region, 128 centres: about 8x faster); both take the first maximum
        return torch.from_numpy(_fps_numpy(x.numpy(), y.numpy(), z.numpy(), dist.numpy(), current[:, 0].numpy(), m))
    return _fps_torch(x, y, z, dist, current, m)


def _fps_start(
    points: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The coordinate rows ``x, y, z (B, P)`` of ``points``, the running distances ``(B, P)`` and
    the first centres ``(B, 1)`` of :func:`farthest_point_sampling`."""
    x, y, z = (points[..., a].detach().contiguous() for a in range(3))  # (B, P) each: cheaper than (B, P, 3) ops
    w = valid.to(points.dtype)
    n = w.sum(1).clamp(min=1.0)
    mx, my, mz = ((c * w).sum(1, keepdim=True) / n[:, None] for c in (x, y, z))
    # invalid points carry distance -1, so they are never the argmax while a valid point remains
    d_mean = (x - mx) ** 2 + (y - my) ** 2 + (z - mz) ** 2
    current = torch.where(valid, d_mean, torch.full_like(d_mean, -1.0)).argmax(1, keepdim=True)
    dist = torch.where(valid, torch.full_like(d_mean, math.inf), torch.full_like(d_mean, -1.0))
    return x, y, z, dist, current


def _fps_torch(
    x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, dist: torch.Tensor, current: torch.Tensor, m: int
) -> torch.Tensor:
    """The loop of :func:`farthest_point_sampling` in torch (any device): coordinate rows ``(B,
    P)``, running distances ``dist (B, P)`` (updated in place), first centres ``current (B, 1)``."""
    out = torch.empty(x.shape[0], m, dtype=torch.long, device=x.device)
    for i in range(m):
        out[:, i] = current[:, 0]
        d = (x - x.gather(1, current)) ** 2
        d += (y - y.gather(1, current)) ** 2
        d += (z - z.gather(1, current)) ** 2
        torch.minimum(dist, d, out=dist)
        current = dist.argmax(1, keepdim=True)
    return out


def _fps_numpy(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, dist: np.ndarray, current: np.ndarray, m: int
) -> np.ndarray:
    """The loop of :func:`farthest_point_sampling` on ``(B, P)`` coordinate rows, the running
    distances ``dist (B, P)`` (updated in place) and the first centres ``current (B,)``: ``(B, m)``."""
    if x.shape[0] == 1:
        return _fps_numpy_row(x[0], y[0], z[0], dist[0], int(current[0]), m)[None]
    out = np.empty((x.shape[0], m), dtype=np.int64)
    rows = np.arange(x.shape[0])
    for i in range(m):
        out[:, i] = current
        d = (x - x[rows, current][:, None]) ** 2
        d += (y - y[rows, current][:, None]) ** 2
        d += (z - z[rows, current][:, None]) ** 2
        np.minimum(dist, d, out=dist)
        current = dist.argmax(1)
    return out


def _fps_numpy_row(x: np.ndarray, y: np.ndarray, z: np.ndarray, dist: np.ndarray, current: int, m: int) -> np.ndarray:
    """:func:`_fps_numpy` of one row ``(P,)`` (a lone scene, as sampling sees): the centre's
    coordinates as scalars and the distances into two reused buffers, the same arithmetic in the
    same order, so the same picks, in about half the time (a 1366-point region, 128 centres)."""
    out = np.empty(m, dtype=np.int64)
    d, e = np.empty_like(x), np.empty_like(x)
    for i in range(m):
        out[i] = current
        np.subtract(x, x[current], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, y[current], out=e)
        np.multiply(e, e, out=e)
        d += e
        np.subtract(z, z[current], out=e)
        np.multiply(e, e, out=e)
        d += e
        np.minimum(dist, d, out=dist)
        current = int(dist.argmax())
    return out


@dataclass
class Grouping:
    """Which points form each token (no gradient; can be computed in DataLoader workers).

    Attributes:
        centre: ``(B, T)`` point index of each token's centre.
        neighbours: ``(B, T, k)`` point indices of its kNN group; neighbour_mask ``(B, T, k)``.
        token_mask: ``(B, T)`` the token exists (its region has points).
    """

    centre: torch.Tensor
    neighbours: torch.Tensor
    neighbour_mask: torch.Tensor
    token_mask: torch.Tensor


def patches(
    points: torch.Tensor, valid: torch.Tensor, m: int, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``m`` farthest-point centres among the ``valid (B, P)`` points of ``points (B, P, 3)`` and
    each one's ``k`` nearest valid points: centre indices ``(B, m)``, neighbour indices ``(B, m,
    k)`` and which neighbours exist ``(B, m, k)`` (fewer than ``k`` valid points: the rest are
    masked)."""
    idx = farthest_point_sampling(points, valid, m)
    centres = torch.gather(points, 1, idx[..., None].expand(-1, -1, 3))
    d = torch.cdist(centres, points).masked_fill(~valid[:, None, :], math.inf)
    dist, nb = d.topk(min(k, points.shape[1]), dim=-1, largest=False)
    return idx, nb, torch.isfinite(dist)


def valid_first(
    points: torch.Tensor, valid: torch.Tensor, size_min: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each row's ``valid (B, P)`` points of ``points (B, P, 3)`` first, in their original order,
    cut to the largest row's count (at least ``size_min``), so that FPS and kNN run over a
    region's size instead of the whole cloud: ``order (B, size)`` (indices into ``P``), the points
    ``(B, size, 3)`` and which of them are valid ``(B, size)``."""
    size = max(int(valid.sum(-1).max()) if valid.numel() else 0, size_min)
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[:, :size]
    return order, torch.gather(points, 1, order[..., None].expand(-1, -1, 3)), torch.gather(valid, 1, order)


@torch.no_grad()
def make_grouping(cfg: PolicyConfig, points: torch.Tensor, point_mask: torch.Tensor, regions: torch.Tensor) -> Grouping:
    """Token groups of ``points (B, P, 3)``: ``groups_all`` over the valid points, then
    ``groups_per_region`` from each region ``regions (B, R, P)``, neighbours within the region."""
    B, P, _ = points.shape
    R = regions.shape[1]
    region_valid = regions & point_mask[:, None, :]
    k = min(cfg.group_size, P)
    c_all, n_all, m_all = patches(points, point_mask, cfg.groups_all, k)
    # regions: FPS and kNN over each region's own points; indices map back through ``order``
    order, sub_points, sub_valid = valid_first(points.repeat_interleave(R, dim=0), region_valid.reshape(B * R, P), k)
    c_sub, n_sub, m_reg = patches(sub_points, sub_valid, cfg.groups_per_region, k)
    c_reg = torch.gather(order, 1, c_sub)
    n_reg = torch.gather(order, 1, n_sub.flatten(1)).view_as(n_sub)
    g = cfg.groups_per_region
    token_mask = torch.cat(
        (point_mask.any(-1, keepdim=True).expand(B, cfg.groups_all), region_valid.any(-1).repeat_interleave(g, dim=1)),
        dim=1,
    )
    return Grouping(
        centre=torch.cat((c_all, c_reg.reshape(B, R * g)), dim=1),
        neighbours=torch.cat((n_all, n_reg.reshape(B, R * g, k)), dim=1),
        neighbour_mask=torch.cat((m_all, m_reg.reshape(B, R * g, k)), dim=1),
        token_mask=token_mask,
    )


def group_points(points: torch.Tensor, grouping: Grouping) -> torch.Tensor:
    """``(B, T, k, 3)``: the neighbours of every token group, gathered from ``points (B, P, 3)``."""
    B, T, k = grouping.neighbours.shape
    return torch.gather(points, 1, grouping.neighbours.reshape(B, T * k, 1).expand(-1, -1, 3)).view(B, T, k, 3)


class PointTokenizer(nn.Module):
    """``(points (B, P, 3), grouping) -> (tokens (B, T, width), token_mask (B, T))``.

    ``T = groups_all + R * groups_per_region``; points in normalised scene units.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        hidden = cfg.width
        self.local = nn.Sequential(nn.Linear(3, 32), nn.GELU(), nn.Linear(32, 64), nn.GELU())
        self.pooled = nn.Sequential(nn.Linear(2 * 64, hidden), nn.GELU(), nn.Linear(hidden, cfg.width))
        self.position = nn.Linear(2 * 3 * cfg.fourier_bands, cfg.width)
        self.source = nn.Embedding(1 + cfg.num_regions, cfg.width)  # 0: whole cloud, 1 + r: region r

    def forward(self, points: torch.Tensor, grouping: Grouping) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        centres = torch.gather(points, 1, grouping.centre[..., None].expand(-1, -1, 3))
        nb = group_points(points, grouping)
        h = self.local((nb - centres[:, :, None]) / cfg.group_scale)  # (B, T, k, 64)
        nmask = grouping.neighbour_mask[..., None]
        h_max = h.masked_fill(~nmask, torch.finfo(h.dtype).min).amax(2)
        # a token of an empty region has no neighbours: zeros, not -inf (masked later, but a NaN
        # value would still poison attention as 0 * NaN)
        h_max = torch.where(nmask.any(2), h_max, torch.zeros_like(h_max))
        h_mean = (h * nmask).sum(2) / nmask.sum(2).clamp(min=1)
        source = torch.cat(
            (
                torch.zeros(cfg.groups_all, dtype=torch.long),
                torch.arange(1, cfg.num_regions + 1).repeat_interleave(cfg.groups_per_region),
            )
        ).to(points.device)
        tokens = (
            self.pooled(torch.cat((h_max, h_mean), dim=-1))
            + self.position(fourier_features(centres, cfg.fourier_bands))
            + self.source(source)[None]
        )
        return tokens, grouping.token_mask


SHAPE_ENTRIES = torch.tensor([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)])
"""The entries of a symmetric 3x3 shape tensor the network reads."""
SHAPE_GAIN = 8.0
"""The network reads shapes as ``SHAPE_GAIN (R^T C R - I / 3)`` (:func:`shape_entries`): a cable
clamp's patches differ from isotropic by 0.1 - 0.2 along against across its slot, scaled here to
the order of the Fourier features beside them so that a zero-started projection learns it as
fast."""


def group_shapes(points: torch.Tensor, grouping: Grouping) -> torch.Tensor:
    """``(B, T, 3, 3)``: the covariance of each token group's points about their mean, divided
    by its trace (so only the patch's form counts, not its size or the point density); the
    isotropic ``I / 3`` for a group of fewer than two points."""
    nb = group_points(points, grouping)
    m = grouping.neighbour_mask[..., None].to(points.dtype)
    count = m.sum(2, keepdim=True)
    d = (nb - (nb * m).sum(2, keepdim=True) / count.clamp(min=1)) * m
    cov = d.transpose(-1, -2) @ d  # (B, T, 3, 3)
    trace = cov.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None]
    iso = torch.eye(3, dtype=points.dtype, device=points.device) / 3
    ok = (count[..., 0, :, None] > 1) & (trace > 1e-12)
    return torch.where(ok, cov / trace.clamp(min=1e-12), iso)


def shape_entries(shape: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3) -> (..., 6)``: ``SHAPE_GAIN (C - I / 3)`` at :data:`SHAPE_ENTRIES`."""
    iso = torch.eye(3, dtype=shape.dtype, device=shape.device) / 3
    return SHAPE_GAIN * (shape - iso)[..., SHAPE_ENTRIES[:, 0], SHAPE_ENTRIES[:, 1]]


def region_shapes(cfg: PolicyConfig, shapes: torch.Tensor, token_mask: torch.Tensor) -> torch.Tensor:
    """``(B, S, 2, 3, 3)``: the mean group shape ``(B, T, 3, 3)`` of each stage's o_manipulated and
    o_env tokens (``I / 3`` for an empty region)."""
    B = shapes.shape[0]
    g, R = cfg.groups_per_region, cfg.num_regions
    per = shapes[:, cfg.groups_all :].reshape(B, R, g, 3, 3)
    m = token_mask[:, cfg.groups_all :].reshape(B, R, g, 1, 1).to(shapes.dtype)
    iso = torch.eye(3, dtype=shapes.dtype, device=shapes.device) / 3
    mean = (per * m).sum(2) / m.sum(2).clamp(min=1)
    return torch.where(m.sum(2) > 0, mean, iso).view(B, cfg.s_max, 2, 3, 3)


AXIS_PATCHES, AXIS_NEIGHBOURS = 128, 16
"""Patches of :func:`region_patch_shapes`: more and smaller than the token groups (16 of 24
points per region). On 60 training and 30 held-out cable scenes the principal axis of the
clamp's mean patch shape lies 2.6 and 2.4 deg (median) from the slot's axis, 93% and 100% within
10 deg, against 5.0 and 4.9 deg, 70% and 77%, from the clamp's 16 token groups (a short
script)."""


@torch.no_grad()
def region_patch_shapes(points: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """``(B, AXIS_PATCHES, 3, 3)``: the shapes (:func:`group_shapes`) of :data:`AXIS_PATCHES`
    patches of :data:`AXIS_NEIGHBOURS` points spread over the ``region (B, P)`` points of ``points
    (B, P, 3)``; ``I / 3`` each for an empty region."""
    _, sub_points, sub_valid = valid_first(points, region, 1)
    idx, nb, nb_mask = patches(sub_points, sub_valid, AXIS_PATCHES, AXIS_NEIGHBOURS)  # empty region: no neighbours
    grouping = Grouping(idx, nb, nb_mask, nb_mask.any(-1))
    # FPS repeats points in a region smaller than AXIS_PATCHES: repeated patches weigh the same
    return group_shapes(sub_points, grouping)


def canonical_yaw(shape: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3) -> (..., 3, 3)``: the turn about z whose x axis is the principal horizontal
    axis of a shape tensor (the larger eigenvector of its xy block); the identity where that block
    is isotropic.

    The axis angle is half the angle of the xy block's deviatoric part ``(xx - yy, 2 xy)``, taken
    in (-90, 90] deg: an axis names no direction, so a scene turned by a half turn gets the same
    frame, and the network sees it turned by that half turn."""
    return yaw_turn(axis_angle(shape))


def axis_angle(shape: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3) -> (...)``: :func:`canonical_yaw`'s angle [rad], in (-pi/2, pi/2]."""
    return 0.5 * torch.atan2(2 * shape[..., 0, 1], shape[..., 0, 0] - shape[..., 1, 1])  # atan2(0, 0) = 0


def yaw_turn(angle: torch.Tensor) -> torch.Tensor:
    """``(...) -> (..., 3, 3)``: the turns about z by ``angle`` [rad]."""
    z = torch.tensor([0.0, 0.0, 1.0], dtype=angle.dtype, device=angle.device)
    return so3_exp(angle[..., None] * z)


FACES_MIN_STRENGTH = 0.6
"""The least :func:`faces_yaw` strength at which ``canonical_frame = "faces"`` takes the frame
from a region's faces. On the training scenes of ``runs/data6`` (``benchmarks/scene_frame.py``):
a grasped box's 0.52 - 0.90 (52 of 53 at 0.6 or more), a cable clamp's 0.66 - 0.86 (all 60), a
mug rack's 0.26 - 0.68 (15 of 60), and at most 0.51 for the regions of pouring, placement and the
other grasped objects (60, 60 and 147 scenes), whose frames stay those of :func:`canonical_yaw`."""


def faces_yaw(shapes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(..., G, 3, 3) -> (angle (...), strength (...))``: the turn about z [rad], in (-pi/4,
    pi/4], that lines x up with the vertical faces of patches ``shapes`` that stand square to
    each other, and how strongly they do, in [0, 1].

    A patch on a vertical face has an xy block of rank one along the face, angle ``psi``; its
    deviatoric part ``(xx - yy, 2 xy) = m (cos 2 psi, sin 2 psi)``. A box's faces lie at ``theta``
    and ``theta + 90 deg``, so their doubled angles point opposite ways and cancel in the mean
    where the camera sees two faces alike, which leaves :func:`canonical_yaw`'s axis to the
    leftovers (up to 45 deg off the faces in one training box scene in five); their quadrupled
    angles agree. ``m (cos 4 psi, sin 4 psi) = ((dx^2 - dy^2) / m, 2 dx dy / m)`` averaged over
    the patches gives ``4 theta``, and its length over the mean ``m`` is the strength: 1 for
    faces exactly square to each other, about 0 for a round or irregular region."""
    dx, dy = shapes[..., 0, 0] - shapes[..., 1, 1], 2 * shapes[..., 0, 1]
    m = torch.hypot(dx, dy)
    safe = m.clamp(min=1e-12)
    c4, s4 = ((dx**2 - dy**2) / safe).mean(-1), (2 * dx * dy / safe).mean(-1)
    strength = torch.hypot(c4, s4) / m.mean(-1).clamp(min=1e-12)
    return 0.25 * torch.atan2(s4, c4), strength


def canonical_faces_yaw(shapes: torch.Tensor) -> torch.Tensor:
    """``(..., G, 3, 3) -> (..., 3, 3)``: :func:`canonical_yaw` of the patches' mean shape, turned
    onto the region's faces where they stand square to each other (:func:`faces_yaw` strength
    at least :data:`FACES_MIN_STRENGTH`): of the four turns that line x up with a face, the one
    nearest the principal axis. Turning the region turns the principal axis and the faces alike,
    so the frame turns with it (up to the half turn an axis leaves open). A box's grasps then lie
    along the frame's axes, its closing axis within 0.4 deg of one (median, 53 training box scenes
    of ``runs/data6``, ``benchmarks/scene_frame.py``; 2.7 deg with the principal axis alone, and
    more than 10 deg off in 21% of scenes against 2%), and so does a clamp's slot (0.5 deg median
    over 60 training cable scenes against 2.6 deg, none against four more than 10 deg off)."""
    axis = axis_angle(shapes.mean(-3))
    quarter, strength = faces_yaw(shapes)
    on_faces = quarter + torch.round((axis - quarter) / (math.pi / 2)) * (math.pi / 2)
    return yaw_turn(torch.where(strength >= FACES_MIN_STRENGTH, on_faces, axis))
