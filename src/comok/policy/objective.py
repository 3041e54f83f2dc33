"""From a loader batch to network inputs, and the denoising score-matching loss.

The loss follows :mod:`comok.policy.diffusion`: each scene's target chain (one valid chain of its
label set, drawn by the loader) is noised ``draws`` times at levels drawn log-uniformly, all pose
tokens of a chain at the same level; the network's 6-vectors are regressed onto the normalised
denoising vectors, mean squared error over the real slots only (the keypoint slots of held-object
stages optionally weighted ``affordance_weight`` times the frame slots). The scene is encoded once and
shared by its draws, so more draws cost only decoder passes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from comok.data import schema as keys
from comok.policy.diffusion import NoiseSchedule, add_noise
from comok.policy.model import ComokPolicy, PolicyInputs, pack_poses, pose_valid
from comok.policy.text import TextCache


def inputs_from_batch(batch: Mapping[str, Any], texts: TextCache, device: torch.device | str = "cpu") -> PolicyInputs:
    """Network inputs of a :func:`comok.data.loader.collate` batch (text embeddings from ``texts``)."""
    stage_mask = batch[keys.STAGE_MASK]
    return PolicyInputs(
        points=batch[keys.POINTS].float(),
        point_mask=torch.ones(batch[keys.POINTS].shape[:2], dtype=torch.bool),
        manipulated=batch[keys.MANIPULATED_MASK],
        env=batch[keys.ENV_MASK],
        task_text=texts.embed(batch[keys.TASK_TEXT]),
        stage_text=texts.embed_nested(batch[keys.STAGE_TEXTS], stage_mask.shape[1]),
        stage_mask=stage_mask,
        frame_mask=batch[keys.FRAME_MASK],
        is_gripper=batch[keys.IS_GRIPPER],
        deformable=batch[keys.DEFORMABLE],
    ).to(device)


def target_poses(batch: Mapping[str, Any]) -> torch.Tensor:
    """Ground-truth pose tokens ``(B, L, 4, 4)`` of a batch (padded slots are identity)."""
    packed: torch.Tensor = pack_poses(batch[keys.T_AFFORDANCE].float(), batch[keys.T_ACTION_SEQ].float())
    return packed


def denoising_loss(
    model: nn.Module,
    inputs: PolicyInputs,
    T0: torch.Tensor,
    schedule: NoiseSchedule,
    draws: int = 4,
    generator: torch.Generator | None = None,
    affordance_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean squared error of the denoising vectors over real slots; also its translation and
    rotation parts. ``model`` is a :class:`ComokPolicy` (or its DDP wrapper); ``T0 (B, L, 4, 4)``
    in normalised scene units."""
    core: ComokPolicy = model.module if hasattr(model, "module") else model  # type: ignore[assignment]
    B, L = T0.shape[:2]
    s = schedule.sample_levels((B, draws), generator)
    T0n = T0.cpu()[:, None].expand(B, draws, L, 4, 4)
    T_s, target = add_noise(T0n, s[..., None].expand(B, draws, L), schedule, generator)
    pred = model(inputs, T_s.to(T0.device), s.to(T0.device))
    err = (pred - target.to(T0.device)) ** 2  # (B, draws, L, 6)
    valid = pose_valid(core.cfg, inputs.stage_mask, inputs.frame_mask, inputs.is_gripper)
    slot_w = torch.where(core.slot_index == 0, affordance_weight, 1.0).to(err.dtype)  # (L,): slot 0 = T_affordance
    w = (valid.to(err.dtype) * slot_w)[:, None, :, None].expand_as(err)
    denom = w.sum().clamp(min=1.0)
    loss = (err * w).sum() / denom
    with torch.no_grad():
        half = denom / 2
        parts = {
            "loss_t": float((err[..., :3] * w[..., :3]).sum() / half),
            "loss_r": float((err[..., 3:] * w[..., 3:]).sum() / half),
        }
    return loss, parts
