"""From sampled pose tokens to :class:`~comok.action.ActionChain` candidates in metres.

:func:`predict_batch` runs the sampler on a loader batch (the layout of stages and frames, the
region masks and texts come with it) and maps the candidates back to the stored world frame
(``inv(T_aug) @ denormalise(T)``); :func:`chains_from_tokens` builds the chains.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from comok.action import GRIPPER, ActionChain, Stage
from comok.data import schema as keys
from comok.data.loader import batch_to_metres
from comok.policy.checkpoint import LoadedPolicy
from comok.policy.model import unpack_poses
from comok.policy.objective import inputs_from_batch
from comok.policy.sampler import SamplerConfig, sample_candidates


def tokens_to_world(T: torch.Tensor, batch: Mapping[str, Any]) -> torch.Tensor:
    """Candidates ``(B, N, L, 4, 4)`` in normalised units -> metres in the stored world frame."""
    metres = batch_to_metres(T.double(), batch)
    T_aug_inv = torch.linalg.inv(batch[keys.T_AUG].double())
    out: torch.Tensor = T_aug_inv[:, None, None] @ metres
    return out


def chains_from_tokens(
    T_w: torch.Tensor,
    scores: torch.Tensor,
    stage_texts: Sequence[str],
    manipulated: Sequence[str],
    num_frames: Sequence[int],
    deformable: Sequence[bool],
    s_max: int,
) -> list[ActionChain]:
    """Chains from one scene's candidates ``T_w (N, L, 4, 4)`` [m] and ``scores (N,)``, best first.

    Rotations are re-orthonormalised in float64 (the sampler's float32 drifts by ~1e-7)."""
    T_aff, T_seq = unpack_poses(T_w, s_max)
    order = torch.argsort(scores, descending=True)
    chains = []
    for n in order.tolist():
        stages = []
        for s, (text, who, k, soft) in enumerate(zip(stage_texts, manipulated, num_frames, deformable, strict=True)):
            frames = _rigid(T_seq[n, s, :k])
            if who == GRIPPER:
                stages.append(Stage.gripper(text, frames))
            else:
                stages.append(Stage.held(text, who, _rigid(T_aff[n, s]), frames, deformable=soft))
        chains.append(ActionChain(tuple(stages), score=float(scores[n])))
    return chains


def _rigid(T: torch.Tensor) -> np.ndarray[Any, np.dtype[np.float64]]:
    A = T.detach().double().numpy().copy()
    U, _, Vt = np.linalg.svd(A[..., :3, :3])
    D = np.ones((*A.shape[:-2], 3))
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    A[..., :3, :3] = (U * D[..., None, :]) @ Vt
    A[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return A


@torch.inference_mode()
def predict_batch(
    policy: LoadedPolicy,
    batch: Mapping[str, Any],
    manipulated: Sequence[Sequence[str]],
    sampler: SamplerConfig | None = None,
    generator: torch.Generator | None = None,
) -> list[list[ActionChain]]:
    """Candidate chains for every scene of a loader batch (``manipulated[b]``: the names of each
    stage's o_manipulated, ``"gripper"`` for gripper stages), best first."""
    T, scores = sample_batch(policy, batch, sampler, generator)
    return chains_of_batch(policy, batch, manipulated, T, scores)


def sample_batch(
    policy: LoadedPolicy,
    batch: Mapping[str, Any],
    sampler: SamplerConfig | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sampler on a loader batch: pose tokens ``(B, N, L, 4, 4)`` (normalised units) and
    ranking scores ``(B, N)``, ranked by the policy's ranking head where the sampler's ranking asks
    for it (:mod:`comok.policy.ranker`) and the head knows the scene's task."""
    inputs = inputs_from_batch(batch, policy.texts)
    return sample_candidates(policy.model, inputs, sampler, generator, policy.ranker, list(batch[keys.TASK]))


def chains_of_batch(
    policy: LoadedPolicy,
    batch: Mapping[str, Any],
    manipulated: Sequence[Sequence[str]],
    T: torch.Tensor,
    scores: torch.Tensor,
) -> list[list[ActionChain]]:
    """:func:`predict_batch`'s chains from sampled tokens ``T (B, N, L, 4, 4)`` and ``scores (B, N)``."""
    T_w = tokens_to_world(T, batch)
    out = []
    for b in range(T.shape[0]):
        n_stages = int(batch[keys.STAGE_MASK][b].sum())
        out.append(
            chains_from_tokens(
                T_w[b],
                scores[b],
                batch[keys.STAGE_TEXTS][b][:n_stages],
                manipulated[b][:n_stages],
                batch[keys.NUM_FRAMES][b][:n_stages].tolist(),
                batch[keys.DEFORMABLE][b][:n_stages].tolist(),
                policy.model.cfg.s_max,
            )
        )
    return out


def predict_cloud(
    policy: LoadedPolicy,
    cloud: Any,
    plan: Any,
    sampler: SamplerConfig | None = None,
    seed: int = 0,
    grounder: Any = None,
    regions: list[Any] | None = None,
) -> list[ActionChain]:
    """Candidate chains for a user's cloud (:class:`~comok.sensors.PointCloud`, world frame) and a
    :class:`~comok.planning.task_planner.Plan`, best first.

    Regions come from the cloud's labels, or from ``grounder`` for objects the cloud does not
    label. When the grounding finds several instances (two mugs), each region hypothesis gets its
    own candidates (the sampler's count each) and all are ranked together. A ``regions`` list
    receives the policy's resampled cloud labelled with the regions it used
    (:func:`comok.policy.observation.region_cloud`, for the point-cloud checks) when the grounding
    gave some of them and found one instance each; otherwise it stays empty (a labelled cloud is
    its own; with several hypotheses each candidate has its own regions).
    """
    from comok.policy.observation import batch_from_cloud, hypothesis_count, region_cloud, unlabelled_regions

    cfg = policy.model.cfg
    manipulated = [s.manipulated for s in plan.stages]
    chains: list[ActionChain] = []
    batch, resampled = batch_from_cloud(cloud, plan, cfg.s_max, cfg.k_max, seed=seed, grounder=grounder)
    hypotheses = hypothesis_count(batch)
    if regions is not None and grounder is not None and hypotheses == 1 and unlabelled_regions(cloud, plan):
        regions.append(region_cloud(batch, resampled, plan))
    for k in range(hypotheses):
        if k > 0:
            batch, _ = batch_from_cloud(cloud, plan, cfg.s_max, cfg.k_max, seed=seed, grounder=grounder, hypothesis=k)
        generator = torch.Generator().manual_seed(seed + 1000 * k)
        chains += predict_batch(policy, batch, [manipulated], sampler, generator)[0]
    return sorted(chains, key=lambda c: -(c.score if c.score is not None else -np.inf))
