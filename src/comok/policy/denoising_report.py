"""Where a model has learnt and where not: the denoising error per pose slot, component and noise
level (``comok eval denoising``).

For each scene of a task the ground-truth chain (the one the loader draws) is noised ``draws``
times at each level ``s`` of ``levels`` (:func:`comok.policy.diffusion.add_noise`) and the
network's denoising vector is compared with the target: the mean squared error per real pose slot
and per component ``(t_x, t_y, t_z, r_x, r_y, r_z)``; translations in the world frame, rotations
about the noisy pose's own axes (``r_z``: about its z, the yaw of a frame whose z is up).

How to read it: at small levels the target of every component is a standard normal draw (the
noise itself), so predicting nothing scores 1. A component whose clean value the scene decides
scores near 0 once learnt. 0.5 is what a network scores that does not read the scene for that
component but averages two slots sharing the same clean value (the two frames of a stage that
keep one rotation): their independent noises half cancel. Two modes of the clean value (a slot
direction and its reverse) do not raise the error at small levels, where the noisy pose is near
one of them.

``t_blind`` asks where a pose's *place* comes from: the mean squared error of the translation
components when every noisy pose keeps its noisy position but gets a uniformly random rotation.
Near ``t_x .. t_z`` the network finds the place from the scene; far above them it reads it off
the pose's own rotation (a cable's insert frame at the slot end its yaw points away from), which
the sampler cannot use: its rotations at those levels are still random, so such a network puts
its candidates on a ring around the goal, at the angle of their random yaw.

Beside each of the six components stands the *ideal* denoiser's error on the same noise draws
(:mod:`comok.policy.ideal`: the posterior mean of the target over the scene's label set, what the
loss is minimised by): the floor no training on these labels goes under. The network's excess
over it is what it has still to learn; a component at 1 whose ideal is 1 too has nothing to learn
there (the noisy pose does not tell the labels apart).

Writes ``denoising.md`` (one table per task, cells ``network / ideal``), ``denoising.json`` (every
figure) and ``denoising.png`` (the network's and the ideal's errors as heat maps).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from comok.data.loader import ComokDataset, collate
from comok.errors import InvalidInputError
from comok.fileio import atomic_write_bytes, atomic_write_text
from comok.geometry.so3 import random_rotation
from comok.policy.checkpoint import LoadedPolicy
from comok.policy.diffusion import NoiseSchedule, add_noise
from comok.policy.ideal import ideal_errors, label_tokens
from comok.policy.model import pose_valid
from comok.policy.objective import inputs_from_batch, target_poses

LEVELS = (0.01, 0.03, 0.1, 0.3)
COMPONENTS = ("t_x", "t_y", "t_z", "r_x", "r_y", "r_z", "t_blind")
IDEAL = COMPONENTS[:6]
"""The components the ideal denoiser is given for (``t_blind`` has none: its poses are not the noise model's)."""
BATCH = 8  # scenes per network call


def slot_names(s_max: int, k_max: int) -> list[str]:
    """Names of the pose slots ``(L,)``: ``"s0 affordance"``, ``"s0 frame 0"``, ..."""
    return [f"s{s} affordance" if j == 0 else f"s{s} frame {j - 1}" for s in range(s_max) for j in range(1 + k_max)]


@torch.no_grad()
def denoising_errors(
    policy: LoadedPolicy,
    dataset: ComokDataset,
    indices: Sequence[int],
    levels: Sequence[float] = LEVELS,
    draws: int = 8,
    seed: int = 0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Mean squared error ``(len(levels), L, 7)`` of the denoising vector over the scenes
    ``indices`` and ``draws`` noise draws each (:data:`COMPONENTS`: the six components, then
    ``t_blind``), the ideal denoiser's ``(len(levels), L, 6)`` on the same draws
    (:mod:`comok.policy.ideal`), and the slots real in any of them ``(L,)``. Slots real in only
    some scenes are averaged over those."""
    if not indices:
        raise InvalidInputError("indices", "no scenes to evaluate", "pass at least one sample index")
    if draws < 1:
        raise InvalidInputError("draws", f"must be >= 1, got {draws}")
    model = policy.model.eval()
    cfg = model.cfg
    schedule = NoiseSchedule.for_policy(cfg)
    gen = torch.Generator().manual_seed(seed)
    gen_blind = torch.Generator().manual_seed(seed + 1)  # its own stream: the other figures keep their draws
    L = cfg.num_pose_tokens
    total = np.zeros((len(levels), L, len(COMPONENTS)))
    total_ideal = np.zeros((len(levels), L, len(IDEAL)))
    count = np.zeros(L)
    for start in range(0, len(indices), BATCH):
        chunk = indices[start : start + BATCH]
        items = [dataset[i] for i in chunk]
        labels = [
            label_tokens(dataset.record(i), item, cfg.s_max, cfg.k_max) for i, item in zip(chunk, items, strict=True)
        ]
        batch = collate(items)
        x = inputs_from_batch(batch, policy.texts)
        T0 = target_poses(batch)
        B = T0.shape[0]
        valid = pose_valid(cfg, x.stage_mask, x.frame_mask, x.is_gripper).numpy()  # (B, L)
        memory = model.encode(x)
        for a, level in enumerate(levels):
            s = torch.full((B, draws), float(level))
            T_s, target = add_noise(
                T0[:, None].expand(B, draws, L, 4, 4), s[..., None].expand(B, draws, L), schedule, gen
            )
            err = ((model.denoise(memory, T_s, s) - target) ** 2).mean(1).numpy()  # (B, L, 6)
            blind = T_s.clone()
            blind[..., :3, :3] = random_rotation(B, draws, L, generator=gen_blind)
            err_blind = ((model.denoise(memory, blind, s)[..., :3] - target[..., :3]) ** 2).mean((1, -1)).numpy()
            err = np.concatenate((err, err_blind[..., None]), axis=-1)
            total[a] += (err * valid[..., None]).sum(0)
            for b in range(B):
                ok = torch.from_numpy(valid[b])
                ideal = ideal_errors(T_s[b], target[b], labels[b], ok, level, schedule)  # (L, 6)
                total_ideal[a] += ideal * valid[b][:, None]
        count += valid.sum(0)
    real = count > 0
    per = np.maximum(count, 1)[None, :, None]
    out = np.where(real[None, :, None], total / per, np.nan)
    return out, np.where(real[None, :, None], total_ideal / per, np.nan), real


def task_report(
    policy: LoadedPolicy,
    dataset: ComokDataset,
    task: str,
    scenes: int,
    levels: Sequence[float],
    draws: int,
    seed: int,
    objects: Sequence[str] | None = None,
) -> dict[str, Any]:
    from comok.policy.evaluate import task_indices

    indices = task_indices(dataset, task, scenes, objects)
    if not indices:
        raise InvalidInputError(
            "objects", f"no {task} scene is about {sorted(objects or ())}", "name the objects its scenes are about"
        )
    errors, ideal, real = denoising_errors(policy, dataset, indices, levels, draws, seed)
    names = slot_names(policy.model.cfg.s_max, policy.model.cfg.k_max)
    slots = [int(i) for i in np.flatnonzero(real)]
    return {
        "scenes": len(indices),
        "slots": [names[i] for i in slots],
        "errors": {
            names[i]: {
                f"{lv:g}": {
                    **dict(zip(COMPONENTS, errors[a, i].tolist(), strict=True)),
                    "ideal": dict(zip(IDEAL, ideal[a, i].tolist(), strict=True)),
                }
                for a, lv in enumerate(levels)
            }
            for i in slots
        },
    }


def markdown(report: dict[str, Any]) -> str:
    lines = [
        "# Denoising error per pose slot, component and noise level",
        "",
        f"checkpoint `{report['checkpoint']}` (step {report['step']}), split {report['split']}, seed {report['seed']}, "
        f"{report['draws']} noise draws per scene and level, commit `{report['commit']}`"
        + (f", scenes about {', '.join(report['objects'])} only." if report.get("objects") else "."),
        "",
        "Mean squared error of the normalised denoising vector: 1 = nothing learnt (the target is the",
        "noise), 0 = exact; 0.5 = two slots sharing a clean value averaged without reading the scene.",
        "Each cell: the network / the ideal denoiser of the scene's label set, the floor no training on",
        "these labels goes under (`comok.policy.ideal`). Translations in the world frame, rotations about",
        "the noisy pose's own axes; t_blind: the translation error with the noisy rotations replaced by",
        "random ones (see `docs/policy.md`).",
    ]
    for task, entry in report["tasks"].items():
        lines += ["", f"## {task} ({entry['scenes']} scenes)", "", "| slot | level | " + " | ".join(COMPONENTS) + " |"]
        lines.append("|---|---|" + "---|" * len(COMPONENTS))
        for slot, by_level in entry["errors"].items():
            for level, comp in by_level.items():
                cells = [f"{comp[c]:.2f} / {comp['ideal'][c]:.2f}" for c in IDEAL] + [f"{comp['t_blind']:.2f}"]
                lines.append(f"| {slot} | {level} | " + " | ".join(cells) + " |")
    lines += ["", "![denoising](denoising.png)", ""]
    return "\n".join(lines)


def plot(report: dict[str, Any], path: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(report["tasks"].items())
    rows_max = max(sum(len(v) for v in entry["errors"].values()) for _, entry in tasks)
    fig, axes = plt.subplots(
        2, len(tasks), figsize=(4.0 * len(tasks) + 1.0, 0.32 * rows_max + 2.5), squeeze=False, layout="constrained"
    )
    for col, (task, entry) in enumerate(tasks):
        labels = [f"{slot} @ {level}" for slot, by_level in entry["errors"].items() for level in by_level]
        per_level = [comp for by_level in entry["errors"].values() for comp in by_level.values()]
        for ax, title, names, rows in (
            (axes[0, col], task, COMPONENTS, [[comp[c] for c in COMPONENTS] for comp in per_level]),
            (axes[1, col], f"{task}: ideal", IDEAL, [[comp["ideal"][c] for c in IDEAL] for comp in per_level]),
        ):
            image = ax.imshow(np.asarray(rows), vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(names)), names)
            ax.set_yticks(range(len(labels)), labels, fontsize=6)
            ax.set_title(title)
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.5, label="mean squared error (1: nothing learnt)")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def evaluate_denoising(
    policy: LoadedPolicy,
    data: str | Path | Sequence[str | Path],
    out: str | Path,
    split: str = "heldout",
    tasks: Sequence[str] | None = None,
    scenes: int = 32,
    levels: Sequence[float] = LEVELS,
    draws: int = 8,
    seed: int = 0,
    objects: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The report of the module docstring for ``split`` samples of ``data``, written into ``out``;
    with ``objects``, of the scenes about one of them only (a grasp's object, a placement's moved
    object: :func:`comok.data.schema.scene_object`)."""
    from comok.policy.evaluate import eval_dataset, git_commit

    if not levels or any(not 0 < lv <= 1 for lv in levels):
        raise InvalidInputError("levels", f"must be in (0, 1], got {list(levels)}")
    if scenes < 1:
        raise InvalidInputError("scenes", f"must be >= 1, got {scenes}")
    dataset, present = eval_dataset(policy, data, split)
    missing = sorted(set(tasks or ()) - set(present))
    if missing:
        raise InvalidInputError("tasks", f"{missing} have no {split} samples in {data}", f"tasks present: {present}")
    report: dict[str, Any] = {
        "checkpoint": str(policy.path),
        "step": policy.config.get("step"),
        "split": split,
        "seed": seed,
        "draws": draws,
        "levels": list(levels),
        "objects": sorted(objects) if objects else None,
        "commit": git_commit(),
        "tasks": {t: task_report(policy, dataset, t, scenes, levels, draws, seed, objects) for t in (tasks or present)},
    }
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "denoising.json", json.dumps(report, indent=1))
    atomic_write_text(folder / "denoising.md", markdown(report))
    plot(report, folder / "denoising.png")
    return report
