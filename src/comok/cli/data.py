"""``comok generate ...`` and ``comok data info|show|merge|verify|import-acronym``: make and inspect datasets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from comok.data.schema import SAMPLING
from comok.errors import InvalidInputError
from comok.tasks import TASK_NAMES


def register(sub: Any) -> None:
    """Register both subcommands, ``generate`` and ``data``."""
    register_generate(sub)
    register_data(sub)


def register_generate(sub: Any) -> None:
    from comok.data.generate import cpu_count

    p = sub.add_parser("generate", help="generate a dataset: scenes, fixed-size clouds and ground-truth label sets")
    p.add_argument("--task", required=True, choices=(*TASK_NAMES, "all"), help="task name, or all")
    p.add_argument("--split", choices=("train", "heldout"), default="train", help="object instances (default train)")
    p.add_argument("--num", type=int, required=True, help="samples per task")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (created, or resumed)")
    p.add_argument("--workers", type=int, default=cpu_count(), help="processes (default: all cores)")
    p.add_argument("--shard", default="0/1", help="I/N: make only part I of N of the job (default 0/1)")
    p.add_argument("--seed", type=int, default=0, help="base seed: sample i uses scene seed SEED + i (default 0)")
    p.add_argument("--points", type=int, default=4096, help="points per sample (default 4096)")
    p.add_argument(
        "--sampling", choices=SAMPLING, default="focus", help="cloud resampling (default focus: table capped at 25%%)"
    )
    p.add_argument("--shard-size", type=int, default=64, help="samples per stored shard (default 64)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_generate)


def run_generate(args: argparse.Namespace) -> int:
    from comok.data.generate import GenerateConfig, generate

    config = GenerateConfig(
        task=args.task,
        split=args.split,
        num=args.num,
        out=args.out,
        workers=args.workers,
        shard=parse_shard(args.shard),
        seed=args.seed,
        num_points=args.points,
        sampling=args.sampling,
        shard_size=args.shard_size,
        progress=not args.no_progress,
    )
    summary = generate(config)
    print(
        f"generate {args.task}/{args.split}: computed {summary.samples_computed} samples "
        f"({summary.samples_per_s:.2f}/s), wrote {len(summary.shards_written)} shards; "
        f"{args.out} now holds {summary.dataset_samples} samples"
    )
    return 0


def register_data(sub: Any) -> None:
    p = sub.add_parser("data", help="inspect, verify, merge and import datasets")
    cmds = p.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    info = cmds.add_parser("info", help="counts per task and split, label-set sizes, disk size")
    info.add_argument("dir", type=Path, help="dataset folder")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(run=run_info)
    verify = cmds.add_parser("verify", help="check every shard against the manifest checksums")
    verify.add_argument("dir", type=Path, help="dataset folder")
    verify.set_defaults(run=run_verify)
    show = cmds.add_parser("show", help="PNG of a sample's point cloud with its ground-truth frames")
    show.add_argument("dir", type=Path, help="dataset folder")
    show.add_argument("--index", type=int, default=0, help="sample index (stream order, default 0)")
    show.add_argument("--out", type=Path, default=None, help="PNG path (default DIR/show-INDEX.png)")
    show.set_defaults(run=run_show)
    merge = cmds.add_parser("merge", help="merge datasets (e.g. the --shard parts of one job) into one")
    merge.add_argument("sources", type=Path, nargs="+", help="dataset folders")
    merge.add_argument("--out", type=Path, required=True, help="merged dataset folder")
    merge.set_defaults(run=run_merge)
    acr = cmds.add_parser("import-acronym", help="import Acronym-layout HDF5 grasp files as grasp samples")
    acr.add_argument("files", type=Path, nargs="+", help="Acronym .h5 files")
    acr.add_argument("--mesh-root", type=Path, required=True, help="folder that object/file paths are relative to")
    acr.add_argument("--out", type=Path, required=True, help="dataset folder")
    acr.add_argument("--split", choices=("train", "heldout"), default="train")
    acr.add_argument("--points", type=int, default=4096, help="points per sample (default 4096)")
    acr.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    acr.add_argument("--max-grasps", type=int, default=None, help="keep at most this many grasps per object")
    acr.set_defaults(run=run_import_acronym)


def dataset_info(root: Path) -> dict[str, Any]:
    """Counts per task and split, label-set sizes, shards, missing parts and disk size."""
    import numpy as np

    from comok.data.store import DatasetStore

    store = DatasetStore(root)
    sizes: dict[str, list[int]] = {}
    for s in store.shards():
        sizes.setdefault(f"{s.task}/{s.split}", []).extend(m["num_chains"] for m in store.sample_metas(s.name))
    labels = {
        k: {"min": int(min(v)), "mean": float(np.mean(v)), "max": int(max(v)), "empty": int(sum(x == 0 for x in v))}
        for k, v in sizes.items()
    }
    m = store.manifest
    return {
        "dir": str(root),
        "samples": len(store),
        "counts": m.counts(),
        "label_set_sizes": labels,
        "shards": len(m.shards),
        "num_points": m.num_points,
        "shard_size": m.shard_size,
        "streams": m.streams,
        "missing_shard_starts": store.missing(),
        "disk_bytes": store.disk_bytes(),
        "generator_version": m.generator_version,
    }


def run_info(args: argparse.Namespace) -> int:
    doc = dataset_info(args.dir)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(
        f"{doc['dir']}: {doc['samples']} samples in {doc['shards']} shards, {doc['num_points']} points each, "
        f"{doc['disk_bytes'] / 1e6:.1f} MB on disk ({doc['generator_version']})"
    )
    print(f"{'task':<18} {'split':<8} {'samples':>8} {'chains min/mean/max':>22} {'empty':>6}")
    for task, splits in sorted(doc["counts"].items()):
        for split, n in sorted(splits.items()):
            ls = doc["label_set_sizes"].get(f"{task}/{split}", {"min": 0, "mean": 0.0, "max": 0, "empty": 0})
            sizes = f"{ls['min']}/{ls['mean']:.1f}/{ls['max']}"
            print(f"{task:<18} {split:<8} {n:>8} {sizes:>22} {ls['empty']:>6}")
    for stream, starts in doc["missing_shard_starts"].items():
        print(f"incomplete: {stream} lacks the shards starting at {starts} (rerun its generate command, or merge)")
    return 0


def run_verify(args: argparse.Namespace) -> int:
    from comok.data.store import DatasetStore

    store = DatasetStore(args.dir)
    store.verify()
    print(f"{args.dir}: all {len(store.manifest.shards)} shards match their checksums")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from comok.data.store import DatasetStore
    from comok.sensors import PointCloud
    from comok.worlds.render import plot_cloud

    store = DatasetStore(args.dir)
    record = store.record(args.index)
    cloud = PointCloud(record.points, record.instance, record.names, record.rgb)
    chains = record.chains[:: max(1, len(record.chains) // 12)]
    frames = [c.stages[-1].T_action_seq[-1] for c in chains]
    frames += [s.T_affordance for s in chains[0].stages if not s.is_gripper] if chains else []
    out = args.out or args.dir / f"show-{args.index}.png"
    title = (
        f"{record.task} seed {record.seed} ({record.split}): {len(record.chains)} ground-truth chains\n"
        f"{record.task_text}"
    )
    plot_cloud(out, cloud, frames, title)
    print(f"wrote {out}")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from comok.data.store import merge

    store = merge(args.sources, args.out)
    missing = store.missing()
    print(
        f"merged {len(args.sources)} datasets into {args.out}: {len(store)} samples, {len(store.manifest.shards)} "
        f"shards" + (f"; still missing {missing}" if missing else "")
    )
    return 0


def run_import_acronym(args: argparse.Namespace) -> int:
    from comok.data.acronym import import_acronym

    store = import_acronym(
        args.files, args.out, args.mesh_root, args.split, args.points, args.seed, max_grasps=args.max_grasps
    )
    print(f"imported {len(args.files)} Acronym files into {args.out}: {len(store)} samples")
    return 0


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` (raises naming ``--shard``)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InvalidInputError(
            "--shard", f"{text!r} is not I/N", "e.g. --shard 0/4 for the first of 4 parts"
        ) from None
    if not (n >= 1 and 0 <= i < n):
        raise InvalidInputError("--shard", f"{text!r}: need 0 <= I < N", "e.g. --shard 0/4")
    return i, n
