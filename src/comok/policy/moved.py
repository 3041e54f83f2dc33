"""The held object imagined where a chain moves it: what lies around it there.

A placement is invalid when the object, moved by the stage's object motion, overlaps an obstacle
or stands in the table; a hang, when the mug's body meets the rack. Neither shows in the points
around the place frame alone (``pose_patch``): the object reaches several centimetres from its
keypoint. So each action frame of a held-object stage (``PolicyConfig.moved_object``) also reads
the cloud around its object *as moved there*.

For stage ``s`` with noisy poses ``T_aff`` (its affordance slot) and ``T_k`` (frame ``k``), the
object motion is ``D_k = T_k inv(T_aff)`` (DESIGN's one formula, left-multiplied). The object's
anchors are the centres ``c_m`` of its o_manipulated region's point tokens (``groups_per_region``
of them, farthest-point samples of its observed surface), moved to ``q_m = D_k c_m``. Each moved
anchor reads the nearest cloud point ``p`` that is *not* the object's own (the object has left
where its points are), within ``moved_radius``, and enters as ``u = (p - q_m) / r`` with ``|u|``
and whether one was in reach (``0``, ``1`` and ``0`` when none is), and its place on the object
as seen from the frame, ``(q_m - t_k) / r``: eight numbers, in the frame the network sees the
scene in (a world-frame view: the denoising vector's translation is a world-frame step). A
two-layer MLP per anchor, the mean and the maximum over the object's anchors, then a linear layer
that starts at zero (a model trained without it computes the same function at its first step).

Gripper stages have no object to move (their o_manipulated is the hand, not in the cloud), and
affordance slots are not moved; their term is zero, so a gripper stage's padded affordance slot
changes nothing.

Shapes: anchors ``(B, S, M, 3)``, ``(B, S, M)`` bool; poses ``(B, N, L, 4, 4)`` -> ``(B, N, L, W)``.
The nearest points are found by :class:`comok.policy.patches.CloudIndex`, one per stage, built
once per scene.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from comok.policy.patches import CloudIndex

FEATURES = 8
"""Numbers per moved anchor: u (3), |u| (1), in reach (1), its place on the object seen from the frame (3)."""

HIDDEN = 64
"""Width of the per-anchor MLP."""


@dataclass
class MovedObjects:
    """Per scene and stage: the object's anchors and the cloud without the object.

    Attributes:
        anchors: ``(B, S, M, 3)`` the o_manipulated token centres (normalised, seen frame).
        anchor_mask: ``(B, S, M)`` the anchor exists and its stage is a held-object stage.
        clouds: per stage, the cloud without that stage's o_manipulated points, or None where no
            scene of the batch moves an object in that stage.
    """

    anchors: torch.Tensor
    anchor_mask: torch.Tensor
    clouds: list[CloudIndex | None]


def moved_objects(
    points: torch.Tensor,
    point_mask: torch.Tensor,
    manipulated: torch.Tensor,
    held: torch.Tensor,
    centres: torch.Tensor,
    centre_mask: torch.Tensor,
) -> MovedObjects:
    """:class:`MovedObjects` of a batch: ``points (B, P, 3)``, ``point_mask (B, P)``,
    ``manipulated (B, S, P)``, ``held (B, S)`` (a real stage that moves an object),
    ``centres (B, S, M)`` point indices of each stage's o_manipulated tokens with ``centre_mask``."""
    B, S, M = centres.shape
    anchors = torch.gather(points, 1, centres.reshape(B, S * M, 1).expand(-1, -1, 3)).reshape(B, S, M, 3)
    anchor_mask = centre_mask & held[..., None]
    clouds: list[CloudIndex | None] = []
    for s in range(S):
        moves = bool(anchor_mask[:, s].any())
        clouds.append(CloudIndex(points, point_mask & ~manipulated[:, s]) if moves else None)
    return MovedObjects(anchors, anchor_mask, clouds)


def moved_features(
    cloud: CloudIndex, anchors: torch.Tensor, T_aff: torch.Tensor, T_k: torch.Tensor, radius: float
) -> torch.Tensor:
    """``(B, N, K, M, FEATURES)``: what each anchor ``(B, M, 3)`` of an object reads when the
    object is moved by ``T_k inv(T_aff)`` (``T_aff (B, N, 4, 4)``, ``T_k (B, N, K, 4, 4)``;
    module docstring)."""
    B, N, K = T_k.shape[:3]
    M = anchors.shape[1]
    R_aff, t_aff = T_aff[..., :3, :3], T_aff[..., :3, 3]
    # the anchor in the affordance's frame, then placed by each frame: q = R_k R_aff^T (c - t_aff) + t_k
    local = torch.einsum("bnji,bnmj->bnmi", R_aff, anchors[:, None] - t_aff[:, :, None])  # (B, N, M, 3)
    offset = torch.einsum("bnkij,bnmj->bnkmi", T_k[..., :3, :3], local)  # q - t_k, (B, N, K, M, 3)
    q = offset + T_k[..., None, :3, 3]
    idx, within = cloud.nearest_within(q.reshape(B, N * K * M, 3), 1, radius)
    nearest = torch.gather(cloud.points, 1, idx[..., 0, None].expand(-1, -1, 3)).reshape(B, N, K, M, 3)
    reach = within[..., 0].reshape(B, N, K, M, 1).to(q.dtype)
    u = (nearest - q) / radius * reach
    dist = torch.where(reach > 0, u.norm(dim=-1, keepdim=True), torch.ones_like(reach))
    return torch.cat((u, dist, reach, offset / radius), dim=-1)


def held_stage_slots(
    moved: MovedObjects, slots: torch.Tensor, k_max: int
) -> Iterator[tuple[int, CloudIndex, int, torch.Tensor]]:
    """Per stage that some scene of the batch moves an object in, with its affordance and frame
    slots among ``slots (L',)`` (layout slot numbers): ``(stage, its cloud without the object, the
    affordance's position in slots, the frames' positions (K',))``."""
    K1 = 1 + k_max
    stage, index = slots // K1, slots % K1
    for s, cloud in enumerate(moved.clouds):
        frames = ((stage == s) & (index > 0)).nonzero().flatten()
        aff = ((stage == s) & (index == 0)).nonzero().flatten()
        if cloud is not None and len(frames) and len(aff):
            yield s, cloud, int(aff[0]), frames


class MovedObjectEncoder(nn.Module):
    """Each held-object action frame's moved anchors -> one ``(B, N, L, W)`` term of its token
    (module docstring); zero for every other slot."""

    def __init__(self, width: int, k_max: int, radius: float) -> None:
        super().__init__()
        self.k_max, self.radius = k_max, radius
        self.anchor_net = nn.Sequential(nn.Linear(FEATURES, HIDDEN), nn.GELU(), nn.Linear(HIDDEN, HIDDEN), nn.GELU())
        self.out = nn.Linear(2 * HIDDEN, width)
        nn.init.zeros_(self.out.weight)  # zero start: a warm start computes the same function
        nn.init.zeros_(self.out.bias)

    def forward(self, moved: MovedObjects, T: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """``T (B, N, L', 4, 4)`` at the pose slots ``slots (L',)`` of the layout (all of them in
        training, the real ones when sampling) -> ``(B, N, L', W)``."""
        out = T.new_zeros(*T.shape[:3], self.out.out_features)
        for s, cloud, aff, frames in held_stage_slots(moved, slots, self.k_max):
            feats = moved_features(cloud, moved.anchors[:, s], T[:, :, aff], T[:, :, frames], self.radius)
            f = self.anchor_net(feats)  # (B, N, K, M, H)
            mask = moved.anchor_mask[:, s][:, None, None, :, None]  # (B, 1, 1, M, 1)
            mean = (f * mask).sum(-2) / mask.sum(-2).clamp(min=1)
            # the GELU output is > -0.17, so a masked anchor (-1) never wins over a real one
            peak = f.masked_fill(~mask, -1.0).amax(dim=-2)
            term = self.out(torch.cat((mean, peak), dim=-1))  # (B, N, K, W)
            term = term * mask.any(-2)  # a scene without an object in this stage: no term, not even the bias
            out = out.index_copy(2, frames, term)
        return out
