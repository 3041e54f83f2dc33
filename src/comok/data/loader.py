"""Training batches: a torch ``Dataset`` over one or more dataset folders, task mixing, one valid
chain per sample per step, padding with masks, scene normalisation and augmentation.

Per sample and step (``rng = numpy.random.default_rng([config.seed, epoch, index])``):

1. one chain of the sample's label set is drawn uniformly (the multi-modal target);
2. augmentation ``T_aug`` (rigid, world frame): a rotation about the vertical axis through the
   cloud's box centre (full SO(3) for object-only samples), then a translation jitter; it is applied
   to the points and to every pose of the label (``T' = T_aug @ T``), so labels stay on the points;
   point dropout (dropped points replaced by copies of kept ones, so P is fixed) and Gaussian noise
   then act on the points only (sensor effects);
3. normalisation: ``centre`` = the box centre of the augmented points and ``scale`` = their largest
   distance from it (or ``config.scale``); points become ``(p - centre) / scale`` and pose
   translations likewise, rotations unchanged. :func:`denormalize_poses` maps predictions back to
   metres (in the augmented world; ``inv(T_aug) @`` that gives the stored world frame);
4. stages are padded to ``s_max`` and frames to ``k_max`` with identity poses and false masks.

Batch keys are the constants of :mod:`comok.data.schema` (table in ``docs/data.md``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from comok.data import schema as keys
from comok.data.schema import NO_INSTANCE, SPLITS, SampleRecord, scene_object, task_index
from comok.data.store import DatasetStore, ShardReader
from comok.errors import InvalidInputError
from comok.tasks import TASK_NAMES, check_task_name


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation. Lengths [m]. ``dropout`` is the largest fraction of points dropped per step."""

    rotate_z: bool = True
    so3_object_only: bool = True
    translation_jitter: float = 0.02
    dropout: float = 0.1
    noise_std: float = 0.001

    def __post_init__(self) -> None:
        for key in ("translation_jitter", "noise_std"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise InvalidInputError(f"augment.{key}", f"must be a finite number >= 0 [m], got {value!r}")
        if not (isinstance(self.dropout, int | float) and 0 <= self.dropout < 1):
            raise InvalidInputError("augment.dropout", f"must be in [0, 1), got {self.dropout!r}")


NO_AUGMENT = AugmentConfig(rotate_z=False, so3_object_only=False, translation_jitter=0.0, dropout=0.0, noise_std=0.0)


@dataclass(frozen=True)
class LoaderConfig:
    """What the dataset yields.

    Attributes:
        tasks: Tasks to use (None = all present); splits: which splits.
        task_weights: Task -> mixing weight (a task's share of drawn samples is its weight over
            the sum); None = natural proportions. Tasks left out get weight 0.
        object_weights: Object -> weight of its scenes within their task (the object a scene is
            about, :func:`comok.data.schema.scene_object`: a grasp's object, a placement's moved
            object); objects left out weigh 1, and every task keeps its share. None = all alike.
        s_max, k_max: Padding sizes for stages and frames per stage.
        normalize: Centre and scale the scene; scale: fixed scale [m] (None = per-scene radius).
        augment: Augmentation, or None for none.
        seed: Base seed of chain choice and augmentation; verify: check shard checksums on open.
    """

    tasks: tuple[str, ...] | None = None
    splits: tuple[str, ...] = ("train",)
    task_weights: Mapping[str, float] | None = None
    object_weights: Mapping[str, float] | None = None
    s_max: int = 3
    k_max: int = 3
    normalize: bool = True
    scale: float | None = None
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    seed: int = 0
    verify: bool = True

    def __post_init__(self) -> None:
        for t in self.tasks or ():
            check_task_name(t)
        bad = [s for s in self.splits if s not in SPLITS]
        if bad or not self.splits:
            raise InvalidInputError("splits", f"{self.splits!r} is not a non-empty subset of {SPLITS}")
        for key in ("s_max", "k_max"):
            if not isinstance(getattr(self, key), int) or getattr(self, key) < 1:
                raise InvalidInputError(key, f"must be an integer >= 1, got {getattr(self, key)!r}")
        if self.scale is not None and not (math.isfinite(self.scale) and self.scale > 0):
            raise InvalidInputError("scale", f"must be > 0 [m] or None, got {self.scale!r}")
        if self.task_weights is not None:
            for t, w in self.task_weights.items():
                check_task_name(t)
                if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
                    raise InvalidInputError(f"task_weights[{t!r}]", f"must be a finite number >= 0, got {w!r}")
            if sum(self.task_weights.values()) <= 0:
                raise InvalidInputError("task_weights", "all weights are 0", "give at least one task a weight > 0")
        check_object_weights(self.object_weights)


def check_object_weights(weights: Mapping[str, float] | None, where: str = "object_weights") -> None:
    """Refuse an object weight that is not a finite number > 0, naming it (``where[name]``)."""
    for name, w in (weights or {}).items():
        if not (isinstance(w, int | float) and math.isfinite(w) and w > 0):
            raise InvalidInputError(f"{where}[{name!r}]", f"must be a finite number > 0, got {w!r}")


# ---- geometry helpers (numpy; also used at inference) ----------------------------------------
def normalization(points: NDArray[Any], scale: float | None = None) -> tuple[NDArray[np.float64], float]:
    """``(centre (3,) [m], scale [m])`` of a cloud ``(P, 3)``: box centre, largest distance from it."""
    p = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
    radius = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max()))
    return centre, float(scale) if scale is not None else max(radius, 1e-6)


def normalize_poses(T: Any, centre: Any, scale: Any) -> Any:
    """Poses ``(..., 4, 4)`` in metres -> normalised frame; ``centre`` ``(..., 3)`` and ``scale``
    ``(...)`` broadcast against the poses' leading dims. numpy or torch."""
    out = T.clone() if isinstance(T, torch.Tensor) else np.array(T, dtype=np.float64, copy=True)
    s = scale[..., None] if _is_array(scale) else scale
    out[..., :3, 3] = (out[..., :3, 3] - centre) / s
    return out


def denormalize_poses(T: Any, centre: Any, scale: Any) -> Any:
    """Inverse of :func:`normalize_poses`: normalised poses back to metres."""
    out = T.clone() if isinstance(T, torch.Tensor) else np.array(T, dtype=np.float64, copy=True)
    s = scale[..., None] if _is_array(scale) else scale
    out[..., :3, 3] = out[..., :3, 3] * s + centre
    return out


def batch_to_metres(T: torch.Tensor, batch: Mapping[str, Any]) -> torch.Tensor:
    """Batch poses ``(B, ..., 4, 4)`` (e.g. ``batch[T_ACTION_SEQ]`` or predictions) back to metres in
    each sample's augmented world frame."""
    extra = (1,) * (T.dim() - 3)
    centre = batch[keys.CENTRE].view(-1, *extra, 3).to(T.dtype)
    scale = batch[keys.SCALE].view(-1, *extra).to(T.dtype)
    result: torch.Tensor = denormalize_poses(T, centre, scale)
    return result


def _is_array(x: Any) -> bool:
    return isinstance(x, torch.Tensor | np.ndarray) and x.ndim > 0


def random_rotation(rng: np.random.Generator, about_z_only: bool) -> NDArray[np.float64]:
    """A uniform rotation ``(3, 3)``: about world z, or over SO(3) (normalised Gaussian quaternion)."""
    if about_z_only:
        a = rng.uniform(0.0, 2 * math.pi)
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    w, x, y, z = (q := rng.standard_normal(4)) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def augmentation(
    points: NDArray[Any], object_only: bool, cfg: AugmentConfig, rng: np.random.Generator
) -> NDArray[np.float64]:
    """The rigid augmentation ``T_aug`` ``(4, 4)`` for one sample (identity when nothing is enabled)."""
    T = np.eye(4)
    full = object_only and cfg.so3_object_only
    if full or cfg.rotate_z:
        centre = 0.5 * (points.min(axis=0) + points.max(axis=0)).astype(np.float64)
        R = random_rotation(rng, about_z_only=not full)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ centre
    if cfg.translation_jitter > 0:
        T[:3, 3] += rng.uniform(-cfg.translation_jitter, cfg.translation_jitter, 3)
    return T


class ComokDataset(torch.utils.data.Dataset[dict[str, Any]]):
    """Samples of one or more dataset folders that have a non-empty label set.

    ``dataset[i]`` is one sample's entries (numpy arrays and strings; see :func:`collate`) with the
    chain and augmentation drawn for the current epoch (:meth:`set_epoch`); :meth:`record` gives
    the stored sample with its whole label set (for evaluation against every valid chain).
    """

    def __init__(
        self, roots: str | os.PathLike[str] | Sequence[str | os.PathLike[str]], config: LoaderConfig | None = None
    ) -> None:
        self.config = config or LoaderConfig()
        paths = [roots] if isinstance(roots, str | os.PathLike) else list(roots)
        self.stores = [DatasetStore(p) for p in paths]
        if len({s.manifest.num_points for s in self.stores}) > 1:
            raise InvalidInputError("roots", "the datasets have different point counts", "regenerate with one --points")
        self.entries: list[tuple[int, str, int]] = []  # (store, shard, position)
        tasks: list[int] = []
        for k, store in enumerate(self.stores):
            shards = store.shards(self.config.tasks, self.config.splits)
            if self.config.verify:
                store.verify([s.name for s in shards])
            for s in shards:
                for i, meta in enumerate(store.sample_metas(s.name)):
                    if meta["num_chains"] > 0:
                        self.entries.append((k, s.name, i))
                        tasks.append(task_index(meta["task"]))
        self.task_ids = np.asarray(tasks, np.int64)
        self.epoch = 0
        self._readers: dict[tuple[int, str], ShardReader] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.entries)

    def set_epoch(self, epoch: int) -> None:
        """Draw other chains and augmentations (call before iterating an epoch)."""
        self.epoch = int(epoch)

    def _reader(self, store: int, shard: str) -> ShardReader:
        if os.getpid() != self._pid:  # a DataLoader worker: open zarr in this process
            self._readers, self._pid = {}, os.getpid()
        key = (store, shard)
        if key not in self._readers:
            self._readers[key] = self.stores[store].reader(shard)
        return self._readers[key]

    def meta(self, i: int) -> dict[str, Any]:
        """The stored metadata of sample ``i`` (task, seed, texts, stages, ...), without reading arrays."""
        store, shard, pos = self.entries[i]
        meta: dict[str, Any] = self.stores[store].sample_metas(shard)[pos]
        return meta

    def scene_object(self, i: int) -> str:
        """The object sample ``i`` is about (:func:`comok.data.schema.scene_object`), from its
        stored metadata."""
        stages = self.meta(i)["stages"]
        return scene_object([st["manipulated"] for st in stages], [st.get("env") for st in stages])

    def record(self, i: int) -> SampleRecord:
        store, shard, pos = self.entries[i]
        return self._reader(store, shard).record(pos)

    def sample_weights(self) -> NDArray[np.float64]:
        """Per-sample draw weight giving each task its share of :attr:`LoaderConfig.task_weights`
        and, within a task, each object its :attr:`LoaderConfig.object_weights`."""
        counts = np.bincount(self.task_ids, minlength=len(TASK_NAMES)).astype(np.float64)
        if self.config.task_weights is None:
            w = counts.copy()  # natural proportions
        else:
            w = np.zeros(len(TASK_NAMES))
            for task, weight in self.config.task_weights.items():
                if weight > 0 and counts[task_index(task)] == 0:
                    roots = ", ".join(str(s.root) for s in self.stores)
                    raise InvalidInputError(
                        f"task_weights[{task!r}]",
                        f"no {task} samples in {roots}",
                        "generate them or set its weight to 0",
                    )
                w[task_index(task)] = weight
        within = np.ones(len(self), np.float64)
        if self.config.object_weights:
            names = [self.scene_object(i) for i in range(len(self))]
            within = np.array([self.config.object_weights.get(n, 1.0) for n in names], np.float64)
        totals = np.bincount(self.task_ids, weights=within, minlength=len(TASK_NAMES))
        # a task's weight spread over its samples in proportion to their object weights (all > 0)
        return w[self.task_ids] * within / totals[self.task_ids]

    def __getitem__(self, i: int) -> dict[str, Any]:
        cfg = self.config
        store, shard, pos = self.entries[i]
        reader = self._reader(store, shard)
        meta, arrays, labels = reader.metas[pos], reader.arrays(pos), reader.sample_labels(pos)
        rng = np.random.default_rng([cfg.seed, self.epoch, i])
        num_chains = len(labels["chain_num_stages"])
        c = int(rng.integers(num_chains))
        s_lo = int(labels["chain_num_stages"][:c].sum())
        n_stages = int(labels["chain_num_stages"][c])
        k_all = labels["stage_num_frames"]
        f_lo = int(k_all[:s_lo].sum())
        ks = k_all[s_lo : s_lo + n_stages]
        where = f"{reader.path.name}[{pos}]"
        if n_stages > cfg.s_max or ks.max() > cfg.k_max:
            raise InvalidInputError(
                where,
                f"chain {c} has {n_stages} stages, K up to {ks.max()}",
                f"raise s_max/k_max above {cfg.s_max}/{cfg.k_max}",
            )
        points = arrays["points"].astype(np.float64)
        instance = arrays["instance"].astype(np.int64)
        rgb = arrays.get("rgb")
        aug = cfg.augment or NO_AUGMENT
        T_aug = augmentation(points, bool(meta["object_only"]), aug, rng)
        if aug.dropout > 0:
            keep = rng.random(len(points)) >= rng.uniform(0.0, aug.dropout)
            if keep.any():
                idx = np.arange(len(points))
                idx[~keep] = rng.choice(np.flatnonzero(keep), int((~keep).sum()))
                points, instance = points[idx], instance[idx]
                rgb = None if rgb is None else rgb[idx]
        points = points @ T_aug[:3, :3].T + T_aug[:3, 3]
        if aug.noise_std > 0:
            points = points + rng.normal(0.0, aug.noise_std, points.shape)
        centre, scale = normalization(points, cfg.scale) if cfg.normalize else (np.zeros(3), 1.0)

        def to_frame(T: NDArray[np.float64]) -> NDArray[np.float64]:
            result: NDArray[np.float64] = normalize_poses(T_aug @ T, centre, scale)
            return result

        S, Kx = cfg.s_max, cfg.k_max
        T_aff, T_seq = np.tile(np.eye(4), (S, 1, 1)), np.tile(np.eye(4), (S, Kx, 1, 1))
        frame_mask = np.zeros((S, Kx), bool)
        man_mask, env_mask = np.zeros((S, len(points)), bool), np.zeros((S, len(points)), bool)
        is_gripper, deformable, texts = np.zeros(S, bool), np.zeros(S, bool), [""] * S
        for s in range(n_stages):
            row, k = s_lo + s, int(ks[s])
            T_aff[s] = to_frame(labels["stage_T_affordance"][row])
            T_seq[s, :k] = to_frame(labels["frames"][f_lo : f_lo + k])
            f_lo += k
            frame_mask[s, :k] = True
            inst = int(labels["stage_manipulated"][row])
            is_gripper[s] = inst == NO_INSTANCE
            man_mask[s] = (instance == inst) & (inst != NO_INSTANCE)
            env = meta["stages"][s]["env"] if s < len(meta["stages"]) else None
            if env is not None:
                env_mask[s] = instance == meta["names"].index(env)
            deformable[s] = bool(labels["stage_deformable"][row])
            texts[s] = meta["label_texts"][int(labels["stage_text"][row])]
        has_grasp = bool(labels["chain_has_grasp"][c])
        grasp = to_frame(labels["chain_grasp"][c]) if has_grasp else np.eye(4)
        f32 = np.float32
        return {
            keys.POINTS: ((points - centre) / scale).astype(f32),
            keys.RGB: (np.zeros((len(points), 3), f32) if rgb is None else rgb.astype(f32) / 255.0),
            keys.HAS_RGB: np.asarray(rgb is not None),
            keys.INSTANCE: instance,
            keys.MANIPULATED_MASK: man_mask,
            keys.ENV_MASK: env_mask,
            keys.TASK_ID: np.asarray(task_index(meta["task"]), np.int64),
            keys.STAGE_MASK: np.arange(S) < n_stages,
            keys.FRAME_MASK: frame_mask,
            keys.NUM_FRAMES: frame_mask.sum(axis=1).astype(np.int64),
            keys.IS_GRIPPER: is_gripper & (np.arange(S) < n_stages),
            keys.DEFORMABLE: deformable,
            keys.T_AFFORDANCE: T_aff.astype(f32),
            keys.T_ACTION_SEQ: T_seq.astype(f32),
            keys.T_W_EE_GRASP: grasp.astype(f32),
            keys.HAS_INITIAL_GRASP: np.asarray(has_grasp),
            keys.CENTRE: centre.astype(f32),
            keys.SCALE: np.asarray(scale, f32),
            keys.T_AUG: T_aug.astype(f32),
            keys.NUM_CHAINS: np.asarray(num_chains, np.int64),
            keys.CHAIN_INDEX: np.asarray(c, np.int64),
            keys.INDEX: np.asarray(i, np.int64),
            keys.SEED: np.asarray(meta["seed"], np.int64),
            keys.TASK: meta["task"],
            keys.TASK_TEXT: meta["task_text"],
            keys.STAGE_TEXTS: texts,
        }


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples: arrays become tensors with a leading batch dim, strings become lists."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.from_numpy(np.stack(values)) if isinstance(values[0], np.ndarray) else values
    return out


def make_loader(
    roots: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    config: LoaderConfig | None = None,
    batch_size: int = 32,
    num_workers: int = 0,
    num_samples: int | None = None,
    drop_last: bool = True,
) -> torch.utils.data.DataLoader[dict[str, Any]]:
    """A DataLoader drawing ``num_samples`` (default: the dataset size) samples per epoch with
    replacement, tasks mixed by ``config.task_weights``. Call ``loader.dataset.set_epoch(e)``
    before each epoch for new chains and augmentations (workers are not persistent)."""
    dataset = ComokDataset(roots, config)
    if len(dataset) == 0:
        where = [str(Path(r)) for r in ([roots] if isinstance(roots, str | os.PathLike) else roots)]
        raise InvalidInputError("roots", f"no usable samples in {where}", "check tasks/splits or generate data")
    cfg = dataset.config
    generator = torch.Generator().manual_seed(cfg.seed)
    weights = dataset.sample_weights().tolist()
    sampler = torch.utils.data.WeightedRandomSampler(weights, num_samples or len(dataset), True, generator)
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate,
        drop_last=drop_last,
    )
