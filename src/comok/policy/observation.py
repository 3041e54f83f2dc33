"""A user's observation (any depth sensor) -> the policy's batch, with no ground truth.

The cloud may come from any camera pose, resolution, noise level and point count. It is cleaned
(non-finite points refused, the robot's own gripper points dropped when labelled ``gripper*``),
resampled to the policy's point count with the ``"focus"`` rule of the datasets (the support
surface at most 25%: the instance labelled ``table`` if there is one, else the points within
:data:`SUPPORT_BAND` of the dominant horizontal plane), normalised like the training data and
given the stage layout and region masks of a :class:`~comok.planning.task_planner.Plan`.

Region masks come from the cloud's instance labels: the points of the instance named like each
stage's o_manipulated / o_env role. A cloud without those labels is refused with an error that says
so (a learned region-grounding head replaces this step).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from comok.action import GRIPPER
from comok.data import schema as keys
from comok.data.loader import normalization
from comok.data.schema import resample_indices
from comok.errors import InvalidInputError
from comok.planning.task_planner import Plan
from comok.sensors import PointCloud

INSTANCES_FOUND = "instances_found"
"""Batch entry (int) of :func:`batch_from_cloud`: the most instances grounded for one region."""
SUPPORT = "table"
SUPPORT_BAND = 0.01  # [m]
DEFAULT_POINTS = 4096


def support_mask(cloud: PointCloud) -> NDArray[np.bool_]:
    """Points of the support surface: the ``table`` instance, else the densest horizontal layer
    (a 1 cm band around the most populated 5 mm height bin among the lowest third of the cloud)."""
    if SUPPORT in cloud.names:
        mask: NDArray[np.bool_] = cloud.instance == cloud.names.index(SUPPORT)
        return mask
    z = cloud.points[:, 2].astype(np.float64)
    low = z <= np.quantile(z, 1 / 3)
    if not low.any():
        return np.zeros(len(z), bool)
    bins = np.floor((z[low] - z[low].min()) / 0.005).astype(int)
    mode = z[low].min() + 0.005 * (np.bincount(bins).argmax() + 0.5)
    band: NDArray[np.bool_] = np.abs(z - mode) <= SUPPORT_BAND
    return band


def region(cloud: PointCloud, name: str | None, where: str) -> NDArray[np.bool_]:
    if name is None or name == GRIPPER:
        return np.zeros(len(cloud), bool)
    if name not in cloud.names:
        raise InvalidInputError(
            where,
            f"the cloud has no points labelled {name!r} (labels: {list(cloud.names)})",
            "label the object's points with its role name (instance + names in the .npz)",
        )
    mask: NDArray[np.bool_] = cloud.instance == cloud.names.index(name)
    if not mask.any():
        raise InvalidInputError(where, f"no points of {name!r} survive resampling", "give a denser cloud")
    return mask


def batch_from_cloud(
    cloud: PointCloud,
    plan: Plan,
    s_max: int,
    k_max: int,
    num_points: int = DEFAULT_POINTS,
    seed: int = 0,
    grounder: Any = None,
    hypothesis: int = 0,
) -> tuple[dict[str, Any], PointCloud]:
    """A one-scene batch in the loader's format (``docs/data.md``) and the resampled cloud.

    A stage region whose object has no label in the cloud comes from ``grounder`` (a
    :class:`~comok.policy.grounding_train.Grounder`) when one is given: its ``hypothesis``-th
    instance (largest first; see :func:`region_hypotheses`). An unlabelled ``table`` is the
    support plane (:func:`support_mask`), with or without a grounder."""
    if len(cloud) == 0:
        raise InvalidInputError("points", "the cloud is empty", "check the depth sensor and the workspace crop")
    keep = np.array([not n.startswith(GRIPPER) for n in cloud.names], bool)
    own = (cloud.instance >= 0) & ~keep[np.clip(cloud.instance, 0, None)] if len(cloud.names) else None
    if own is not None and own.any():
        cloud = cloud.select(~own)
    if len(plan.stages) > s_max or any(s.frames > k_max for s in plan.stages):
        raise InvalidInputError("plan", f"{len(plan.stages)} stages / up to {k_max} frames exceed the model", "")
    rng = np.random.default_rng(seed)
    idx = resample_indices(len(cloud), num_points, rng, "focus", cloud.points, support_mask(cloud))
    cloud = PointCloud(
        cloud.points[idx], cloud.instance[idx], cloud.names, None if cloud.rgb is None else cloud.rgb[idx]
    )
    points = cloud.points.astype(np.float64)
    centre, scale = normalization(points)
    S, K, P = s_max, k_max, len(points)
    man, env = np.zeros((S, P), bool), np.zeros((S, P), bool)
    stage_mask, frame_mask = np.arange(S) < len(plan.stages), np.zeros((S, K), bool)
    is_gripper, deformable, texts = np.zeros(S, bool), np.zeros(S, bool), [""] * S
    learned, found = _learned_regions(cloud, plan, (points - centre) / scale, scale, grounder, hypothesis)
    for s, stage in enumerate(plan.stages):
        for masks, name, role in ((man, stage.manipulated, 0), (env, stage.env, 1)):
            where = f"stage {s + 1} o_{'manipulated' if role == 0 else 'env'}"
            if (s, role) in learned:
                masks[s] = learned[(s, role)]
            elif name == SUPPORT and name not in cloud.names:  # an unlabelled table: the support plane
                masks[s] = support_mask(cloud)
            else:
                masks[s] = region(cloud, name, where)
        frame_mask[s, : stage.frames] = True
        is_gripper[s], deformable[s], texts[s] = stage.manipulated == GRIPPER, stage.deformable, stage.text
    batch = {
        keys.POINTS: torch.from_numpy(((points - centre) / scale).astype(np.float32))[None],
        keys.MANIPULATED_MASK: torch.from_numpy(man)[None],
        keys.ENV_MASK: torch.from_numpy(env)[None],
        keys.STAGE_MASK: torch.from_numpy(stage_mask)[None],
        keys.FRAME_MASK: torch.from_numpy(frame_mask)[None],
        keys.NUM_FRAMES: torch.from_numpy(frame_mask.sum(1).astype(np.int64))[None],
        keys.IS_GRIPPER: torch.from_numpy(is_gripper)[None],
        keys.DEFORMABLE: torch.from_numpy(deformable)[None],
        keys.CENTRE: torch.from_numpy(centre.astype(np.float32))[None],
        keys.SCALE: torch.tensor([scale], dtype=torch.float32),
        keys.T_AUG: torch.eye(4)[None],
        keys.TASK: [plan.task],
        keys.TASK_TEXT: [plan.task_text],
        keys.STAGE_TEXTS: [texts],
        INSTANCES_FOUND: found,
    }
    return batch, cloud


def region_cloud(batch: dict[str, Any], cloud: PointCloud, plan: Plan) -> PointCloud:
    """The resampled ``cloud`` of :func:`batch_from_cloud` labelled with the batch's stage regions:
    a point in a stage's o_manipulated or o_env mask gets that object's name (o_manipulated first,
    earlier stages first), other points keep their label or none. This is what the point-cloud
    checks (:mod:`comok.planning.env_check`, :mod:`comok.planning.place_check`) read when the
    regions came from the grounding model instead of labels."""
    names = list(cloud.names)
    instance = cloud.instance.copy()
    free = instance < 0
    for role, key in ((0, keys.MANIPULATED_MASK), (1, keys.ENV_MASK)):
        masks = batch[key][0].numpy()
        for s, stage in enumerate(plan.stages):
            name = stage.manipulated if role == 0 else stage.env
            if name is None or name == GRIPPER or name in cloud.names:
                continue
            if name not in names:
                names.append(name)
            hit = masks[s] & free
            instance[hit], free[hit] = names.index(name), False
    return PointCloud(cloud.points, instance, tuple(names), cloud.rgb)


def unlabelled_regions(cloud: PointCloud, plan: Plan) -> list[tuple[int, int, str]]:
    """``(stage, role, text)`` of every region whose object has no label in ``cloud`` (an unlabelled
    support surface is found geometrically instead: :func:`support_mask`)."""
    out = []
    for s, stage in enumerate(plan.stages):
        for role, name in ((0, stage.manipulated), (1, stage.env)):
            if name is not None and name not in (GRIPPER, SUPPORT) and name not in cloud.names:
                out.append((s, role, stage.text))
    return out


def _learned_regions(
    cloud: PointCloud, plan: Plan, points_norm: NDArray[np.float64], scale: float, grounder: Any, hypothesis: int
) -> tuple[dict[tuple[int, int], NDArray[np.bool_]], int]:
    """The grounded masks of the unlabelled regions (instance ``hypothesis`` of each), and the most
    instances found for any of them (1 when nothing is grounded)."""
    queries = unlabelled_regions(cloud, plan)
    if grounder is None or not queries:
        return {}, 1
    found = grounder.instances(points_norm, scale, [(text, role) for _, role, text in queries])
    out = {}
    for (s, role, _), instances in zip(queries, found, strict=True):
        if not instances:
            name = plan.stages[s].manipulated if role == 0 else plan.stages[s].env
            raise InvalidInputError(
                f"stage {s + 1} o_{'manipulated' if role == 0 else 'env'}",
                f"the grounding model finds no {name!r} in the cloud",
                "check that the object is in view, or label its points",
            )
        out[(s, role)] = instances[min(hypothesis, len(instances) - 1)]
    return out, max(len(f) for f in found)


def hypothesis_count(batch: dict[str, Any], limit: int = 3) -> int:
    """How many region hypotheses a batch from :func:`batch_from_cloud` admits: the most instances
    the grounding model found for any unlabelled region (two mugs: 2), at most ``limit``."""
    return max(1, min(limit, int(batch.get(INSTANCES_FOUND, 1))))


def region_hypotheses(cloud: PointCloud, plan: Plan, grounder: Any, num_points: int = DEFAULT_POINTS,
                      seed: int = 0, limit: int = 3) -> int:  # fmt: skip
    """:func:`hypothesis_count` of the cloud's batch; 1 when every region is labelled."""
    if grounder is None or not unlabelled_regions(cloud, plan):
        return 1
    frames = max(s.frames for s in plan.stages)
    batch, _ = batch_from_cloud(cloud, plan, len(plan.stages), frames, num_points, seed, grounder)
    return hypothesis_count(batch, limit)
