"""Dataset generation: scenes -> fixed-size clouds + full ground-truth label sets -> zarr shards.

Seed derivation (the whole contract of reproducibility):

- sample ``index`` (0-based, per ``(task, split)`` stream) uses scene seed ``seed + index``, i.e.
  ``sample_scene(task, seed + index, split)``;
- its cloud is resampled to ``num_points`` with ``numpy.random.default_rng([seed + index,
  task_index, split_index])`` (``task_index`` into :data:`comok.tasks.TASK_NAMES`, ``split_index``
  into ``("train", "heldout")``);
- shard ``j`` of a stream holds samples ``j * shard_size .. (j + 1) * shard_size - 1`` (the last
  shard of ``num`` may be shorter); ``--shard i/n`` makes the shards ``j`` with ``j % n == i``.

So every sample depends on ``(task, split, seed, index)`` only: any split over workers or machines
makes byte-identical shards, and merging the parts gives the dataset one run would have made.

Each finished sample is first written to ``DIR/.staging/<stream>/<index>.npz`` (atomically); when a
shard's samples are all staged the shard is written (atomically) and its staged files removed. An
interrupted run therefore resumes with nothing lost or duplicated: complete shards are skipped,
staged samples are reused, only the rest is computed.

Per-object work (physics-checked grasp sets) is cached in ``DIR/.cache/grasps`` for the run
(:data:`GRASP_CACHE`; workers inherit it) unless ``$COMOK_CACHE_DIR`` names another folder, see
:mod:`comok.worlds.tasks.cache`.
"""

from __future__ import annotations

import fcntl
import importlib
import importlib.util
import io
import math
import os
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from comok.data.schema import (
    GENERATOR_VERSION,
    SAMPLING,
    SPLITS,
    SampleRecord,
    SceneSample,
    record_from_npz_arrays,
    record_to_npz_arrays,
    resample_indices,
    task_index,
)
from comok.data.store import STAGING, DatasetStore, register_stream, shard_name, write_shard
from comok.errors import ComokError, InvalidInputError
from comok.fileio import atomic_write_bytes
from comok.tasks import TASK_NAMES, check_task_name

DEFAULT_PRODUCER = "comok.data.generate:scene_producer"
SUPPORT = "table"
"""Instance name of the support surface that ``"focus"`` sampling thins out."""
GRASP_CACHE = Path(".cache") / "grasps"
"""Folder (relative to the dataset) of the per-object grasp cache when ``$COMOK_CACHE_DIR`` is unset."""


class GenerationError(ComokError):
    """A sample could not be made; names the task, index and scene seed (one message argument)."""


def scene_seed(base_seed: int, index: int) -> int:
    """Scene seed of sample ``index`` of a stream generated with ``--seed base_seed``."""
    return base_seed + index


def scene_producer(task: str, split: str, seed: int) -> SceneSample:
    """Scene ``seed`` of ``task`` from :mod:`comok.worlds.tasks`: the cloud of the default cameras
    (the parked floating gripper's points removed) and the full ground-truth set."""
    from comok.worlds.tasks import ground_truth, sample_scene
    from comok.worlds.world import default_cameras

    scene = sample_scene(task, seed, split, gripper=True)
    cloud = scene.world.observe(default_cameras())
    if scene.gripper is not None and scene.gripper.base_body in cloud.names:
        cloud = cloud.select(cloud.instance != cloud.names.index(scene.gripper.base_body))
    chains = tuple(ground_truth(scene))
    objects = {name: asset.name for name, asset in scene.world.objects.items()}
    return SceneSample(
        cloud.points,
        cloud.instance,
        cloud.names,
        scene.task_text,
        tuple(scene.stage_texts),
        tuple(scene.manipulated),
        tuple(scene.env),
        chains,
        cloud.rgb,
        objects,
    )


def build_record(
    sample: SceneSample, task: str, split: str, base_seed: int, index: int, num_points: int, sampling: str
) -> SampleRecord:
    """Resample ``sample``'s cloud to ``num_points`` (seeded as the module docstring says) and
    wrap it with its labels as a :class:`SampleRecord`."""
    seed = scene_seed(base_seed, index)
    rng = np.random.default_rng([seed, task_index(task), SPLITS.index(split)])
    support = None
    if SUPPORT in sample.names:
        support = np.asarray(sample.instance) == sample.names.index(SUPPORT)
    keep = resample_indices(len(sample.points), num_points, rng, sampling, sample.points, support)
    return SampleRecord(
        points=np.asarray(sample.points, np.float32)[keep],
        instance=np.asarray(sample.instance, np.int32)[keep],
        names=tuple(sample.names),
        task=task,
        split=split,
        seed=seed,
        index=index,
        task_text=sample.task_text,
        stage_texts=tuple(sample.stage_texts),
        stage_manipulated=tuple(sample.manipulated),
        stage_env=tuple(sample.env),
        chains=tuple(sample.chains),
        rgb=None if sample.rgb is None else np.asarray(sample.rgb, np.uint8)[keep],
        objects=dict(sample.objects),
        object_only=sample.object_only,
        source=sample.source,
    )


@dataclass(frozen=True)
class GenerateConfig:
    """One ``comok generate`` job.

    Attributes:
        task: A task name or ``"all"``; split: ``"train"`` or ``"heldout"``.
        num: Samples per task (stream indices ``0 .. num - 1``); out: dataset folder.
        workers: Processes (``1`` = in this process); shard: ``(i, n)``, this machine's part.
        seed: Base seed; num_points: points per sample; sampling: ``"focus"`` (default), ``"fps"`` or ``"random"``
            (:func:`~comok.data.schema.resample_indices`).
        shard_size: Samples per stored shard (the unit of atomic writes and of ``--shard``).
        producer: ``"module:function"`` with signature ``(task, split, seed) -> SceneSample``.
        progress: Show a progress bar.
    """

    task: str
    split: str
    num: int
    out: Path
    workers: int = 1
    shard: tuple[int, int] = (0, 1)
    seed: int = 0
    num_points: int = 4096
    sampling: str = "focus"
    shard_size: int = 64
    producer: str = DEFAULT_PRODUCER
    progress: bool = True

    def __post_init__(self) -> None:
        if self.task != "all":
            check_task_name(self.task)
        if self.split not in SPLITS:
            raise InvalidInputError("split", f"unknown split {self.split!r}", f"use one of {SPLITS}")
        for key, low in (("num", 1), ("workers", 1), ("num_points", 1), ("shard_size", 1), ("seed", 0)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InvalidInputError(key, f"must be an integer >= {low}, got {value!r}")
        i, n = self.shard
        if not (isinstance(i, int) and isinstance(n, int) and n >= 1 and 0 <= i < n):
            raise InvalidInputError("shard", f"{self.shard!r} is not I/N with 0 <= I < N", "e.g. --shard 0/4")
        if self.sampling not in SAMPLING:
            raise InvalidInputError("sampling", f"unknown method {self.sampling!r}", f"use one of {SAMPLING}")
        if ":" not in self.producer:
            raise InvalidInputError("producer", f"{self.producer!r} is not 'module:function'")
        object.__setattr__(self, "out", Path(self.out))

    @property
    def tasks(self) -> tuple[str, ...]:
        return TASK_NAMES if self.task == "all" else (self.task,)

    def stream_spec(self) -> dict[str, Any]:
        """What a stream must keep constant across resumed and merged runs."""
        return {
            "seed": self.seed,
            "num": self.num,
            "sampling": self.sampling,
            "producer": self.producer,
            "source": "comok.worlds" if self.producer == DEFAULT_PRODUCER else self.producer,
        }


@dataclass(frozen=True)
class SampleJob:
    """One sample to compute in a worker (sent to it by value)."""

    task: str
    split: str
    base_seed: int
    index: int
    num_points: int
    sampling: str
    producer: str
    staged: str

    def fingerprint(self) -> dict[str, Any]:
        keys = ("task", "split", "base_seed", "index", "num_points", "sampling", "producer")
        return {k: getattr(self, k) for k in keys} | {"generator_version": GENERATOR_VERSION}


def resolve_producer(spec: str) -> Callable[[str, str, int], SceneSample]:
    module, _, name = spec.partition(":")
    fn: Callable[[str, str, int], SceneSample] = getattr(importlib.import_module(module), name)
    return fn


def run_job(job: SampleJob) -> tuple[str, int, float]:
    """Compute one sample and stage it; returns (stream, index, seconds)."""
    start = time.perf_counter()
    seed = scene_seed(job.base_seed, job.index)
    try:
        sample = resolve_producer(job.producer)(job.task, job.split, seed)
        record = build_record(sample, job.task, job.split, job.base_seed, job.index, job.num_points, job.sampling)
    except Exception as err:
        raise GenerationError(
            f"{job.task} {job.split} sample {job.index} (scene {job.task!r} seed {seed}) failed: "
            f"{type(err).__name__}: {err}; finished samples are kept, rerun the same command to resume"
        ) from err
    buf = io.BytesIO()
    arrays: dict[str, Any] = {**record_to_npz_arrays(record), "job": np.array(repr(sorted(job.fingerprint().items())))}
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(job.staged, buf.getvalue())
    return f"{job.task}-{job.split}", job.index, time.perf_counter() - start


def load_staged(job: SampleJob) -> SampleRecord | None:
    """The staged sample of ``job``, or None when absent, unreadable or made with other settings."""
    path = Path(job.staged)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        if str(arrays.pop("job")) != repr(sorted(job.fingerprint().items())):
            return None
        return record_from_npz_arrays(arrays)
    except Exception:  # a damaged or foreign file: compute the sample again
        return None


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


@dataclass
class GenerateSummary:
    """What a :func:`generate` call did."""

    out: Path
    samples_written: int
    samples_computed: int
    shards_written: list[str]
    seconds: float
    dataset_samples: int

    @property
    def samples_per_s(self) -> float:
        return self.samples_computed / self.seconds if self.seconds > 0 else math.inf


def plan(config: GenerateConfig, store: DatasetStore) -> dict[tuple[str, int], list[SampleJob]]:
    """The shards of this machine's part still to write, each with its sample jobs."""
    i, n = config.shard
    todo: dict[tuple[str, int], list[SampleJob]] = {}
    for task in config.tasks:
        stream = f"{task}-{config.split}"
        staging = config.out / STAGING / stream
        for j, start in enumerate(range(0, config.num, config.shard_size)):
            count = min(config.shard_size, config.num - start)
            have = store.manifest.shards.get(shard_name(stream, start))
            if j % n != i or (have is not None and have.count >= count and store.shard_path(have.name).is_dir()):
                continue
            todo[(stream, start)] = [
                SampleJob(
                    task,
                    config.split,
                    config.seed,
                    k,
                    config.num_points,
                    config.sampling,
                    config.producer,
                    str(staging / f"{k:08d}.npz"),
                )
                for k in range(start, start + count)
            ]
    return todo


def generate(
    task: str | GenerateConfig,
    split: str = "train",
    num: int = 1,
    out: str | os.PathLike[str] | None = None,
    **options: Any,
) -> GenerateSummary:
    """Run (or resume) a generation job: ``generate(task | "all", split, num, out, workers=...,
    shard=(i, n), seed=...)`` with the other :class:`GenerateConfig` fields as keywords, or
    ``generate(config)``. One job at a time per folder (a file lock on ``out/.lock``)."""

    if isinstance(task, GenerateConfig):
        cfg = task
    elif out is None:
        raise InvalidInputError("out", "no output folder given", "pass out=<dataset folder>")
    else:
        cfg = GenerateConfig(task=task, split=split, num=num, out=Path(out), **options)
    if cfg.producer == DEFAULT_PRODUCER:
        absent = [t for t in cfg.tasks if importlib.util.find_spec(f"comok.worlds.tasks.{t}") is None]
        if absent:
            present = [t for t in TASK_NAMES if t not in absent]
            raise InvalidInputError("task", f"this comok has no world for {absent}", f"generate one of {present}")
    start_time = time.perf_counter()
    store = DatasetStore.create(cfg.out, cfg.num_points, cfg.shard_size)
    lock = open(cfg.out / ".lock", "w")  # noqa: SIM115 - held (and released by the OS on exit) for the whole job
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        raise InvalidInputError(
            "out", f"another job is writing to {cfg.out}", "wait for it or use another --out"
        ) from None
    try:
        with _grasp_cache(cfg.out):
            return _run(cfg, store, start_time)
    finally:
        lock.close()


def _grasp_cache(out: Path) -> AbstractContextManager[object]:
    """Point the on-disk grasp cache at ``out/.cache/grasps`` for the run (set before any worker
    starts, so they inherit it), unless ``$COMOK_CACHE_DIR`` is already set."""
    try:
        from comok.worlds.tasks.cache import ENV, using_cache_dir
    except ImportError:  # no simulator: nothing to cache
        return nullcontext()
    return nullcontext() if os.environ.get(ENV) else using_cache_dir(out.absolute() / GRASP_CACHE)


def _run(cfg: GenerateConfig, store: DatasetStore, start_time: float) -> GenerateSummary:
    tqdm: Any = importlib.import_module("tqdm").tqdm
    for task in cfg.tasks:
        register_stream(store, f"{task}-{cfg.split}", {"task": task, "split": cfg.split, **cfg.stream_spec()})
    todo = plan(cfg, store)
    staged: dict[tuple[str, int], dict[int, SampleRecord]] = {key: {} for key in todo}
    pending: list[SampleJob] = []
    for key, jobs in todo.items():
        Path(jobs[0].staged).parent.mkdir(parents=True, exist_ok=True)
        for job in jobs:
            record = load_staged(job)
            if record is None:
                pending.append(job)
            else:
                staged[key][job.index] = record
    total = sum(len(j) for j in todo.values())
    written: list[str] = []
    bar = tqdm(
        total=total,
        initial=total - len(pending),
        unit="sample",
        disable=not cfg.progress,
        desc=f"generate {cfg.task}/{cfg.split}",
        dynamic_ncols=True,
    )

    def finish(key: tuple[str, int]) -> None:
        jobs = todo[key]
        records = [staged[key][job.index] for job in jobs]
        info = write_shard(cfg.out, key[0], key[1], records)
        store.add_shard(info)
        written.append(info.name)
        for job in jobs:
            Path(job.staged).unlink(missing_ok=True)
        del staged[key]

    def done(stream: str, index: int) -> None:
        key = (stream, index - index % cfg.shard_size)
        job = next(j for j in todo[key] if j.index == index)
        record = load_staged(job)
        if record is None:
            raise InvalidInputError(job.staged, "the staged sample vanished or is unreadable", "rerun the command")
        staged[key][index] = record
        bar.update(1)
        if len(staged[key]) == len(todo[key]):
            finish(key)

    try:
        for key in [k for k in todo if len(staged[k]) == len(todo[k])]:
            finish(key)  # everything was staged before an interruption
        if cfg.workers == 1 or len(pending) <= 1:
            for job in pending:
                done(*run_job(job)[:2])
        else:
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(min(cfg.workers, len(pending)), initializer=_init_worker) as pool:
                for stream, index, _ in pool.imap_unordered(run_job, pending, chunksize=1):
                    done(stream, index)
    finally:
        bar.close()
    for stream_dir in {Path(jobs[0].staged).parent for jobs in todo.values()}:
        if stream_dir.is_dir() and not any(stream_dir.iterdir()):
            stream_dir.rmdir()
    seconds = time.perf_counter() - start_time
    return GenerateSummary(
        cfg.out, sum(len(todo[k]) for k in todo if k not in staged), len(pending), written, seconds, len(store)
    )


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
