"""Labelled candidates for the ranking head, and its fit (``comok ranker label`` / ``fit``).

Labelling: for the first ``scenes`` samples of each wanted task in the data folders (``split``,
unaugmented) the policy samples ``candidates`` chains as it would at prediction, ranked by the
sampler's own score; each chain runs in the sample's world (rebuilt from task, seed and split)
and is checked by the task's success check (:func:`comok.policy.evaluate.execute`). One file per
scene, ``OUT/scenes/<task>_<index>.npz`` (``tokens (N, L, 4, 4)`` float32, the normalised pose
tokens in the sampler's rank order; ``ok (N,)`` bool), written atomically, so a stopped job goes
on where it left off and two jobs on different tasks may share ``OUT``. ``OUT/labels.json`` names
the data folders, split, sampler, seed and the weights digest of the model that sampled them.

Fitting (:func:`fit_ranker`): the frozen network's features of every labelled candidate
(:func:`comok.policy.ranker.candidate_features`, the candidate re-noised at the head's level with
noise seeded by the config's seed), a seeded share ``val_share`` of the scenes held back, one head
fit on the rest (:func:`comok.policy.ranker.fit_head`); the figures on the held-back scenes (top-k
success by the head against the sampler's order, and the mean over all candidates) go into
``ranker.json`` beside the head. ``comok ranker fit`` adds the head to those the model folder has
for other tasks.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from comok.data.loader import collate
from comok.errors import InvalidInputError
from comok.fileio import atomic_write_bytes, atomic_write_text
from comok.policy.checkpoint import LoadedPolicy
from comok.policy.evaluate import eval_dataset, execute, task_indices
from comok.policy.objective import inputs_from_batch
from comok.policy.predict import chains_of_batch
from comok.policy.ranker import Head, RankerConfig, candidate_features, fit_head, top_k_success, weights_digest
from comok.policy.sampler import SamplerConfig, sample_candidates

LABELS, SCENES = "labels.json", "scenes"


def scene_file(out: Path, task: str, index: int) -> Path:
    return out / SCENES / f"{task}_{index:06d}.npz"


def write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    """Write ``labels.json``, or check that the one there matches (an error naming the fix)."""
    path = out / LABELS
    manifest = json.loads(json.dumps(manifest))  # as it reads back (tuples as lists)
    if path.is_file():
        found = json.loads(path.read_text("utf-8"))
        if found != manifest:
            changed = sorted(k for k in manifest.keys() | found.keys() if found.get(k) != manifest.get(k))
            raise InvalidInputError(
                str(out), f"holds labels of another job (differs in {', '.join(changed)})", "choose another --out"
            )
        return
    atomic_write_text(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def label_candidates(
    policy: LoadedPolicy,
    data: Sequence[str | Path],
    out: str | Path,
    tasks: Sequence[str],
    scenes: int,
    candidates: int = 16,
    split: str = "train",
    seed: int = 0,
    progress: bool = True,
    first: int = 0,
) -> int:
    """Label candidates of ``scenes`` samples per task, from its ``first``, into ``out`` (module
    docstring); returns the number of scenes labelled by this call (those already there are
    skipped, also when another job wrote them meanwhile)."""
    from tqdm import tqdm

    out = Path(out)
    dataset, present = eval_dataset(policy, data, split)
    missing = [t for t in tasks if t not in present]
    if missing:
        raise InvalidInputError(
            "tasks", f"{missing} have no {split} samples in {list(map(str, data))}", f"choose among {present}"
        )
    sampler = SamplerConfig(num_candidates=candidates, ranking="renoise")  # the order the figures compare with
    (out / SCENES).mkdir(parents=True, exist_ok=True)
    manifest = {
        "data": [str(Path(d)) for d in data],
        "split": split,
        "seed": seed,
        "sampler": asdict(sampler),
        "weights_sha256": weights_digest(policy.path),
    }
    write_manifest(out, manifest)
    wanted = [(t, i) for t in tasks for i in task_indices(dataset, t, first + scenes)[first:]]
    todo = [(t, i) for t, i in wanted if not scene_file(out, t, i).exists()]
    done = 0
    for task, i in tqdm(todo, desc="label candidates", disable=not progress):
        if scene_file(out, task, i).exists():
            continue
        record = dataset.record(i)
        batch = collate([dataset[i]])
        gen = torch.Generator().manual_seed(seed * 100_003 + i)
        with torch.inference_mode():
            T, scores = sample_candidates(policy.model, inputs_from_batch(batch, policy.texts), sampler, gen)
        chains = chains_of_batch(policy, batch, [record.stage_manipulated], T, scores)[0]
        order = torch.argsort(scores[0], descending=True)  # the chains' order
        ok = np.array([execute(record, c) for c in chains], dtype=bool)
        buffer = io.BytesIO()
        np.savez(buffer, tokens=T[0, order].numpy().astype(np.float32), ok=ok)
        atomic_write_bytes(scene_file(out, task, i), buffer.getvalue())
        done += 1
    return done


def read_labels(out: str | Path) -> tuple[dict[str, Any], list[tuple[str, int, np.ndarray, np.ndarray]]]:
    """``labels.json`` and every scene's ``(task, index, tokens (N, L, 4, 4), ok (N,))``, sorted."""
    out = Path(out)
    path = out / LABELS
    if not path.is_file():
        raise InvalidInputError(str(out), f"no {LABELS}", "label candidates first with `comok ranker label`")
    manifest = json.loads(path.read_text("utf-8"))
    scenes = []
    for file in sorted((out / SCENES).glob("*.npz")):
        task, index = file.stem.rsplit("_", 1)
        try:
            with np.load(file, allow_pickle=False) as z:
                tokens, ok = z["tokens"], z["ok"]
        except (OSError, ValueError, KeyError) as exc:
            raise InvalidInputError(str(file), f"corrupt label file ({exc})", "delete it and label again") from exc
        if tokens.ndim != 4 or tokens.shape[-2:] != (4, 4) or ok.shape != tokens.shape[:1]:
            raise InvalidInputError(
                str(file), f"tokens {tokens.shape} / ok {ok.shape} do not match", "delete it and label again"
            )
        scenes.append((task, int(index), tokens, ok))
    if not scenes:
        raise InvalidInputError(str(out), "no labelled scenes", "label candidates first with `comok ranker label`")
    return manifest, scenes


@torch.inference_mode()
def labelled_features(
    policy: LoadedPolicy,
    manifest: dict[str, Any],
    scenes: Sequence[tuple[str, int, Any, Any]],
    progress: bool,
    cfg: RankerConfig,
    generator: torch.Generator,
) -> torch.Tensor:
    """The features ``(S, N, F)`` of every labelled candidate (equal ``N`` across scenes) for a
    head of config ``cfg``, the re-noising drawn from ``generator``."""
    from tqdm import tqdm

    dataset, _ = eval_dataset(policy, manifest["data"], manifest["split"])
    out = []
    for _, i, tokens, _ in tqdm(scenes, desc="ranker features", disable=not progress):
        memory = policy.model.encode(inputs_from_batch(collate([dataset[i]]), policy.texts), cfg.moved)
        T = torch.from_numpy(tokens)[None]
        out.append(candidate_features(policy.model, memory, T, cfg, generator=generator)[0])
    return torch.stack(out)


def fit_ranker(
    policy: LoadedPolicy,
    labels: str | Path | Sequence[str | Path],
    cfg: RankerConfig | None = None,
    progress: bool = True,
    tasks: Sequence[str] | None = None,
) -> Head:
    """Fit one ranking head for ``policy`` on the labelled candidates in ``labels``: one folder of
    ``comok ranker label``, or several (jobs on other data), each holding other scenes (module
    docstring); ``tasks``: only those tasks' scenes (default: every task labelled)."""
    cfg = cfg or RankerConfig()
    generator = torch.Generator().manual_seed(cfg.seed)
    folders = [labels] if isinstance(labels, (str, Path)) else list(labels)
    digest = weights_digest(policy.path)
    scenes: list[tuple[str, int, np.ndarray, np.ndarray]] = []
    parts: list[torch.Tensor] = []
    seen: dict[tuple[Any, ...], str] = {}
    for folder in folders:
        manifest, found = read_labels(folder)
        if manifest["weights_sha256"] != digest:
            raise InvalidInputError(
                str(folder),
                "was labelled with other network weights",
                "label again with this model (`comok ranker label`)",
            )
        found = [scene for scene in found if tasks is None or scene[0] in tasks]
        for task, index, _, _ in found:  # one scene in two folders would sit on both sides of the split
            key = (tuple(manifest["data"]), manifest["split"], task, index)
            if key in seen:
                raise InvalidInputError(
                    str(folder), f"holds {task} scene {index}, as {seen[key]} does", "fit on folders of other scenes"
                )
            seen[key] = str(folder)
        if found:
            parts.append(labelled_features(policy, manifest, found, progress, cfg, generator))
        scenes += found
    if not scenes:
        raise InvalidInputError(
            ", ".join(map(str, folders)), f"holds no labelled scenes of {list(tasks or [])}", "choose labelled tasks"
        )
    if len({s[2].shape[0] for s in scenes}) != 1:
        raise InvalidInputError(
            ", ".join(map(str, folders)),
            "scenes hold different candidate counts",
            "label every scene with one --candidates",
        )
    features = torch.cat(parts)
    ok = torch.from_numpy(np.stack([s[3] for s in scenes]))
    scene_task = np.array([s[0] for s in scenes])
    perm = torch.randperm(len(scenes), generator=torch.Generator().manual_seed(cfg.seed))
    n_val = round(cfg.val_share * len(scenes))
    val, train = perm[:n_val], perm[n_val:]
    head = fit_head(features, ok, train, cfg, progress)
    figures: dict[str, Any] = {
        "labels": [str(f) for f in folders],
        "scenes": len(scenes),
        "train_scenes": len(train),
        "val_scenes": n_val,
    }
    with torch.no_grad():
        logits = head(features)
    for task in sorted(set(scene_task.tolist())):
        rows = val[torch.from_numpy(scene_task[val.numpy()] == task)]
        if len(rows) == 0:
            continue
        k = min(cfg.top_k, ok.shape[1])
        figures[task] = {
            "val_scenes": len(rows),
            "all_candidates": float(ok[rows].float().mean()),
            f"top{k}_sampler": float(ok[rows, :k].float().mean()),
            f"top{k}_ranker": top_k_success(logits[rows], ok[rows], k),
        }
    return Head(head, tuple(sorted(set(scene_task.tolist()))), cfg, figures)
