"""What one dataset sample holds, how it is flattened into arrays, and the names of the batch tensors.

A :class:`SampleRecord` is one observation (a fixed-size world-frame point cloud with instance
labels) together with its task, its stage list and its whole ground-truth label set (every valid
:class:`~comok.action.ActionChain`). :func:`encode_record` turns it into flat arrays plus a JSON
dict, :func:`decode_record` is the exact inverse; the store concatenates those arrays over a shard
(ragged label sets become counts + concatenated rows, see ``docs/data.md``).

Batch keys are the constants below; :data:`BATCH_TABLE` gives shape, dtype and meaning of each
(``B`` batch, ``P`` points, ``S`` = ``s_max`` stages, ``K`` = ``k_max`` frames).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import GRIPPER, ActionChain, Stage
from comok.errors import InvalidInputError
from comok.tasks import TASK_NAMES, check_task_name

GENERATOR_VERSION = "comok.data/6"
"""Written into every sample; bump it when generation changes what a seed produces. 3: the
cable-insertion keypoint's x points to the inserted end; 4: cable free ends reach 3/4 of the slot;
5: the cameras see at 320 x 240 instead of 160 x 120 (four times the object points); 6: more
training shapes of the fixtures (racks 30 instead of 6, clamps 24 instead of 3, ropes 24 instead
of 6), so a model learns the stick and the slot rather than a few instances (held-out instances
and scenes unchanged)."""
SPLITS: tuple[str, ...] = ("train", "heldout")
NO_INSTANCE = -1
"""Instance id of ``"gripper"`` (not a point-cloud instance), of a missing ``o_env`` and of unlabelled points."""

# ---- batch keys -------------------------------------------------------------------------------
POINTS = "points"
RGB = "rgb"
HAS_RGB = "has_rgb"
INSTANCE = "instance"
MANIPULATED_MASK = "manipulated_mask"
ENV_MASK = "env_mask"
TASK_ID = "task_id"
STAGE_MASK = "stage_mask"
FRAME_MASK = "frame_mask"
NUM_FRAMES = "num_frames"
IS_GRIPPER = "is_gripper"
DEFORMABLE = "deformable"
T_AFFORDANCE = "T_affordance"
T_ACTION_SEQ = "T_action_seq"
T_W_EE_GRASP = "T_w_ee_grasp"
HAS_INITIAL_GRASP = "has_initial_grasp"
CENTRE = "centre"
SCALE = "scale"
T_AUG = "T_aug"
NUM_CHAINS = "num_chains"
CHAIN_INDEX = "chain_index"
INDEX = "index"
SEED = "seed"
TASK = "task"
TASK_TEXT = "task_text"
STAGE_TEXTS = "stage_texts"

BATCH_TABLE: tuple[tuple[str, str, str, str], ...] = (
    (POINTS, "(B, P, 3)", "float32", "points, normalised: (p_aug - centre) / scale"),
    (RGB, "(B, P, 3)", "float32", "colour in [0, 1] (zeros where has_rgb is false)"),
    (HAS_RGB, "(B,)", "bool", "the sample has colour"),
    (INSTANCE, "(B, P)", "int64", "per-point instance id (index into the sample's names), -1 unlabelled"),
    (MANIPULATED_MASK, "(B, S, P)", "bool", "points of each stage's o_manipulated (all false for gripper stages)"),
    (ENV_MASK, "(B, S, P)", "bool", "points of each stage's o_env (all false when it has none)"),
    (TASK_ID, "(B,)", "int64", "index of the task in comok.tasks.TASK_NAMES"),
    (STAGE_MASK, "(B, S)", "bool", "stage s exists in the sampled chain"),
    (FRAME_MASK, "(B, S, K)", "bool", "frame k of stage s exists (false on padded stages)"),
    (NUM_FRAMES, "(B, S)", "int64", "K of each stage, 0 on padded stages"),
    (IS_GRIPPER, "(B, S)", "bool", "the stage moves the gripper (T_affordance = TCP, not predicted)"),
    (DEFORMABLE, "(B, S)", "bool", "the stage moves a deformable object's grasped patch"),
    (T_AFFORDANCE, "(B, S, 4, 4)", "float32", "keypoint at observation time, normalised frame; identity if padded"),
    (T_ACTION_SEQ, "(B, S, K, 4, 4)", "float32", "keypoint targets, normalised frame; identity if padded"),
    (T_W_EE_GRASP, "(B, 4, 4)", "float32", "end effector at the grasp for chains starting in hand, else identity"),
    (HAS_INITIAL_GRASP, "(B,)", "bool", "T_w_ee_grasp is meaningful"),
    (CENTRE, "(B, 3)", "float32", "normalisation centre [m] in the augmented world frame"),
    (SCALE, "(B,)", "float32", "normalisation scale [m]: one normalised unit in metres"),
    (T_AUG, "(B, 4, 4)", "float32", "augmentation: stored world frame -> augmented world frame (rigid)"),
    (NUM_CHAINS, "(B,)", "int64", "size of the sample's ground-truth label set"),
    (CHAIN_INDEX, "(B,)", "int64", "which chain of the set this step's target is"),
    (INDEX, "(B,)", "int64", "dataset index of the sample"),
    (SEED, "(B,)", "int64", "scene seed of the sample"),
    (TASK, "list[str] (B)", "str", "task name"),
    (TASK_TEXT, "list[str] (B)", "str", "global task sentence"),
    (STAGE_TEXTS, "list[list[str]] (B, S)", "str", "sub-task sentence per stage, '' when padded"),
)
"""Every batch entry: (key, shape, dtype, meaning). Poses are ``T_a_b`` 4x4 with normalised translation."""


@dataclass(frozen=True, eq=False)
class SceneSample:
    """What a producer returns for one scene, before the cloud is resampled to a fixed count.

    Attributes:
        points: ``(N, 3)`` float32 world frame [m]; ``instance`` ``(N,)`` int32 into ``names``;
            ``rgb`` ``(N, 3)`` uint8 or None.
        task_text, stage_texts, manipulated, env: As in :class:`SampleRecord`.
        chains: The full ground-truth label set.
        objects: Instance name -> asset name (e.g. ``"mug" -> "mug-heldout-003"``).
        object_only: The scene is one object without table (full SO(3) augmentation is valid).
        source: Where it came from, e.g. ``"comok.worlds"`` or ``"acronym:<file>"``.
    """

    points: NDArray[np.float32]
    instance: NDArray[np.int32]
    names: tuple[str, ...]
    task_text: str
    stage_texts: tuple[str, ...]
    manipulated: tuple[str, ...]
    env: tuple[str | None, ...]
    chains: tuple[ActionChain, ...]
    rgb: NDArray[np.uint8] | None = None
    objects: Mapping[str, str] = field(default_factory=dict)
    object_only: bool = False
    source: str = "comok.worlds"


def scene_object(manipulated: Sequence[str], env: Sequence[str | None]) -> str:
    """The object a scene is about, from its stages' o_manipulated and o_env: the last stage's
    moved object, or for a gripper stage its o_env (what a grasp picks up); ``"-"`` when neither
    names one."""
    moved, target = manipulated[-1], env[-1]
    return moved if moved != GRIPPER else (target or "-")


@dataclass(frozen=True, eq=False)
class SampleRecord:
    """One stored sample.

    Attributes:
        points: ``(P, 3)`` float32, world frame [m], fixed count P.
        instance: ``(P,)`` int32, index into ``names`` or -1 (unlabelled).
        names: Instance names; also holds every object a stage moves or acts on.
        task, split, seed, index: Task name, object split, scene seed, and the sample's index in
            its ``(task, split)`` stream (``seed = base_seed + index`` for generated data).
        task_text: The global task sentence.
        stage_texts, stage_manipulated, stage_env: The stage list: sub-task sentence, o_manipulated
            (``"gripper"`` or an instance name) and o_env (instance name or None) of each stage.
        chains: The ground-truth label set (may be empty when a scene has no valid answer).
        rgb: ``(P, 3)`` uint8 or None.
        objects: Instance name -> object asset name (carries the shape instance and its split).
        object_only, source, generator_version: See :class:`SceneSample` and :data:`GENERATOR_VERSION`.
    """

    points: NDArray[np.float32]
    instance: NDArray[np.int32]
    names: tuple[str, ...]
    task: str
    split: str
    seed: int
    index: int
    task_text: str
    stage_texts: tuple[str, ...]
    stage_manipulated: tuple[str, ...]
    stage_env: tuple[str | None, ...]
    chains: tuple[ActionChain, ...]
    rgb: NDArray[np.uint8] | None = None
    objects: Mapping[str, str] = field(default_factory=dict)
    object_only: bool = False
    source: str = "comok.worlds"
    generator_version: str = GENERATOR_VERSION

    def __post_init__(self) -> None:
        check_task_name(self.task)
        if self.split not in SPLITS:
            raise InvalidInputError("record.split", f"unknown split {self.split!r}", f"use one of {SPLITS}")
        pts = np.ascontiguousarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise InvalidInputError("record.points", f"shape {pts.shape}: expected finite (P, 3) metres")
        inst = np.ascontiguousarray(self.instance, dtype=np.int32)
        names = tuple(self.names)
        if inst.shape != (len(pts),) or (inst.size and (inst.min() < NO_INSTANCE or inst.max() >= len(names))):
            raise InvalidInputError("record.instance", f"must be ({len(pts)},) ids in [-1, {len(names)})")
        if self.rgb is not None:
            rgb = np.ascontiguousarray(self.rgb, dtype=np.uint8)
            if rgb.shape != pts.shape:
                raise InvalidInputError("record.rgb", f"shape {rgb.shape}, expected {pts.shape}")
            object.__setattr__(self, "rgb", rgb)
        n = len(self.stage_texts)
        if len(self.stage_manipulated) != n or len(self.stage_env) != n:
            raise InvalidInputError("record.stage_*", "stage_texts, stage_manipulated and stage_env differ in length")
        chains = tuple(self.chains)
        wanted = [*self.stage_manipulated, *(e for e in self.stage_env if e is not None)]
        wanted += [s.manipulated for c in chains for s in c.stages]
        missing = [m for m in dict.fromkeys(wanted) if m != GRIPPER and m not in names]
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "instance", inst)
        object.__setattr__(self, "names", names + tuple(missing))  # unseen objects get ids without points
        object.__setattr__(self, "chains", chains)
        object.__setattr__(self, "objects", dict(self.objects))

    @property
    def num_points(self) -> int:
        return len(self.points)

    def instance_id(self, name: str | None) -> int:
        """Index of ``name`` in ``names``; -1 for ``"gripper"`` and None."""
        return NO_INSTANCE if name is None or name == GRIPPER else self.names.index(name)


POSE_ARRAYS = ("chain_grasp", "stage_T_affordance", "frames")
LABEL_ARRAYS: dict[str, tuple[type, tuple[int, ...]]] = {
    "chain_num_stages": (np.int32, ()),
    "chain_score": (np.float64, ()),
    "chain_has_grasp": (np.bool_, ()),
    "chain_grasp": (np.float64, (4, 4)),
    "stage_num_frames": (np.int32, ()),
    "stage_manipulated": (np.int32, ()),
    "stage_deformable": (np.bool_, ()),
    "stage_text": (np.int32, ()),
    "stage_T_affordance": (np.float64, (4, 4)),
    "frames": (np.float64, (4, 4)),
}
"""Flattened label arrays: ``chain_*`` one row per chain, ``stage_*`` one per chain stage, ``frames``
one per action frame, each concatenated in chain order (dtype, trailing shape)."""


def encode_record(record: SampleRecord) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    """Split ``record`` into its JSON metadata and flat arrays (points, labels; see :data:`LABEL_ARRAYS`)."""
    label_texts = list(dict.fromkeys([*record.stage_texts, *(s.task for c in record.chains for s in c.stages)]))
    rows: dict[str, list[Any]] = {k: [] for k in LABEL_ARRAYS}
    for chain in record.chains:
        rows["chain_num_stages"].append(len(chain.stages))
        rows["chain_score"].append(chain.score)
        rows["chain_has_grasp"].append(chain.T_w_ee_grasp is not None)
        rows["chain_grasp"].append(np.eye(4) if chain.T_w_ee_grasp is None else chain.T_w_ee_grasp)
        for stage in chain.stages:
            rows["stage_num_frames"].append(stage.num_frames)
            rows["stage_manipulated"].append(record.instance_id(stage.manipulated))
            rows["stage_deformable"].append(stage.deformable)
            rows["stage_text"].append(label_texts.index(stage.task))
            rows["stage_T_affordance"].append(stage.T_affordance)
            rows["frames"].extend(stage.T_action_seq)
    arrays: dict[str, NDArray[Any]] = {}
    for key, (dtype, shape) in LABEL_ARRAYS.items():
        arrays[key] = np.asarray(rows[key], dtype=dtype).reshape((len(rows[key]), *shape))
    arrays["points"] = record.points
    arrays["instance"] = record.instance
    if record.rgb is not None:
        arrays["rgb"] = record.rgb
    meta = {
        "task": record.task,
        "split": record.split,
        "seed": record.seed,
        "index": record.index,
        "task_text": record.task_text,
        "names": list(record.names),
        "stages": [
            {"text": t, "manipulated": m, "env": e}
            for t, m, e in zip(record.stage_texts, record.stage_manipulated, record.stage_env, strict=True)
        ],
        "label_texts": label_texts,
        "num_chains": len(record.chains),
        "objects": dict(record.objects),
        "object_only": record.object_only,
        "source": record.source,
        "generator_version": record.generator_version,
    }
    return meta, arrays


def decode_chains(meta: Mapping[str, Any], labels: Mapping[str, NDArray[Any]]) -> tuple[ActionChain, ...]:
    """Rebuild the label set from one sample's flat label arrays (offsets start at 0)."""
    names, texts = meta["names"], meta["label_texts"]
    chains, s, f = [], 0, 0
    for c in range(len(labels["chain_num_stages"])):
        stages = []
        for _ in range(int(labels["chain_num_stages"][c])):
            k = int(labels["stage_num_frames"][s])
            inst = int(labels["stage_manipulated"][s])
            stages.append(
                Stage(
                    task=texts[int(labels["stage_text"][s])],
                    manipulated=GRIPPER if inst == NO_INSTANCE else names[inst],
                    T_action_seq=labels["frames"][f : f + k],
                    T_affordance=labels["stage_T_affordance"][s],
                    deformable=bool(labels["stage_deformable"][s]),
                )
            )
            s, f = s + 1, f + k
        grasp = labels["chain_grasp"][c] if bool(labels["chain_has_grasp"][c]) else None
        chains.append(ActionChain(tuple(stages), float(labels["chain_score"][c]), grasp))
    return tuple(chains)


def decode_record(meta: Mapping[str, Any], arrays: Mapping[str, NDArray[Any]]) -> SampleRecord:
    """The exact inverse of :func:`encode_record`."""
    stages = meta["stages"]
    return SampleRecord(
        points=arrays["points"],
        instance=arrays["instance"],
        names=tuple(meta["names"]),
        task=meta["task"],
        split=meta["split"],
        seed=int(meta["seed"]),
        index=int(meta["index"]),
        task_text=meta["task_text"],
        stage_texts=tuple(s["text"] for s in stages),
        stage_manipulated=tuple(s["manipulated"] for s in stages),
        stage_env=tuple(s["env"] for s in stages),
        chains=decode_chains(meta, arrays),
        rgb=arrays.get("rgb"),
        objects=meta["objects"],
        object_only=bool(meta["object_only"]),
        source=meta["source"],
        generator_version=meta["generator_version"],
    )


def record_to_npz_arrays(record: SampleRecord) -> dict[str, NDArray[Any]]:
    """Arrays for ``numpy.savez`` (no pickled objects): the flat arrays plus ``meta`` as JSON text."""
    meta, arrays = encode_record(record)
    return {**arrays, "meta": np.array(json.dumps(meta, sort_keys=True))}


def record_from_npz_arrays(arrays: Mapping[str, NDArray[Any]]) -> SampleRecord:
    """Inverse of :func:`record_to_npz_arrays`."""
    meta = json.loads(str(arrays["meta"]))
    return decode_record(meta, {k: v for k, v in arrays.items() if k != "meta"})


def task_index(task: str) -> int:
    """Index of ``task`` in :data:`comok.tasks.TASK_NAMES` (the ``task_id`` batch entry)."""
    return TASK_NAMES.index(check_task_name(task))


# ---- fixed-size clouds --------------------------------------------------------------------------
SAMPLING: tuple[str, ...] = ("focus", "fps", "random")
"""Ways to resample an observed cloud to the fixed point count (see :func:`resample_indices`)."""
SUPPORT_SHARE = 0.25
"""``"focus"`` sampling: the largest share of the fixed count spent on the support surface (the table)."""


def farthest_point_indices(points: NDArray[np.float32], m: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """``m`` indices of greedy farthest-point sampling from a random start (``m <= len(points)``)."""
    x, y, z = (np.ascontiguousarray(points[:, a], dtype=np.float32) for a in range(3))
    out = np.empty(m, np.int64)
    dist = np.full(len(x), np.inf, np.float32)
    current = int(rng.integers(len(x)))
    for i in range(m):
        out[i] = current
        dx, dy, dz = x - x[current], y - y[current], z - z[current]
        d2 = dx * dx
        d2 += dy * dy
        d2 += dz * dz
        np.minimum(dist, d2, out=dist)
        current = int(dist.argmax())
    return out


def resample_indices(
    n: int, m: int, rng: np.random.Generator, method: str, points: Any = None, support: Any = None
) -> NDArray[np.int64]:
    """Indices ``(m,)`` of a fixed-size subset of ``n`` points. With ``n >= m``: farthest-point
    (``"fps"``, from ``4 m`` random candidates), uniform without replacement (``"random"``) or
    ``"focus"``: farthest-point sampling in which the points of the boolean ``support`` mask
    ``(n,)`` (the table, which otherwise takes most of a tabletop cloud) get at most
    :data:`SUPPORT_SHARE` of the count and the objects the rest (all of them when they have fewer
    points; the support then fills up). With ``n < m``: all points, then uniform draws with
    replacement to fill up."""
    if n == 0:
        raise InvalidInputError("points", "the scene's cloud is empty", "check the cameras see the workspace")
    if n < m:
        return np.concatenate([rng.permutation(n), rng.integers(0, n, m - n)])
    if method == "random":
        return np.sort(rng.choice(n, m, replace=False))
    if method == "focus" and support is not None:
        on = np.asarray(support, bool)
        idx_support, idx_objects = np.flatnonzero(on), np.flatnonzero(~on)
        m_objects = min(len(idx_objects), m - min(len(idx_support), int(SUPPORT_SHARE * m)))
        m_support = m - m_objects
        parts = [
            idx[resample_indices(len(idx), k, rng, "fps", np.asarray(points)[idx])]
            for idx, k in ((idx_objects, m_objects), (idx_support, m_support))
            if k > 0
        ]
        return np.sort(np.concatenate(parts))
    pool = np.sort(rng.choice(n, min(n, 4 * m), replace=False))
    return np.sort(pool[farthest_point_indices(np.asarray(points)[pool], m, rng)])
