"""Evaluation of the generated action distribution on held-out instances (``comok eval actions``).

Per task, for each evaluated scene the policy samples ``num_candidates`` chains:

- sparse tasks (mug on rack, cable insertion): every candidate's error to the closest
  ground-truth chain of the scene's full label set, at the *action*: the last frame of the last
  stage (the keypoint's goal: handle on the stick, rope end in the slot). Translation [mm] =
  distance of the frame origins, rotation [deg] = geodesic angle; the closest chain minimises
  ``t + 0.1 m/rad * angle``. Reported with the *realised* error too: the candidate's object motion
  ``T_action @ inv(T_affordance)`` applied to the true keypoint (what execution would achieve),
  and the *keypoint* error: the last stage's predicted ``T_affordance`` to the closest true one.
- dense tasks (grasp, stable placement): the ratio of valid candidates, valid meaning the chain
  executed in the task world passes its physics success check (grasp: lift and shake; placement:
  on the table within 1 cm, upright within 15 degrees, touching no obstacle, released, moved). The
  top-ranked candidate and the next ``check - 1`` in rank order are executed: as the network
  gives them (``valid_ratio``) and, with ``refine``, refined on the observed cloud
  (:mod:`comok.planning.refine`, the robot's own points left out; ``valid_ratio_refined``). With
  ``grasp_check`` the table also gives the valid ratio of the first ``check`` candidates in the
  order ``comok predict`` writes them and episodes plan them (refined when ``refine`` is set, then
  :func:`comok.planning.ordering.order_candidates`: by the clearance of their grasps, held objects
  moved through their ``o_env`` behind, then releases into another object last).
  Both are also broken down by the object the scene is about (``valid_by_object``: a grasp's
  o_env, a placement's moved object), since a task's objects fail in their own ways (a mug's rim
  grasps, a box's closing axis across its short side).
- stable placement also gets the paper's own measure over *every* candidate, without physics: the
  three criteria (placement point within 1 cm of the table, upright within 15 degrees, no obstacle
  penetrated) on the object moved by the candidate's object motion
  (:func:`comok.worlds.tasks.stable_placement.placement_criteria`), of the network's candidates
  and of the refined ones. It does not judge the grasp stage, which the executed ratio does.
- mug on rack / cable insertion / pour also get the executed success of the top-ranked candidate
  when ``execute_sparse`` is set, and with ``grasp_check`` that of the first in checked order
  (refined first when ``refine`` is set).

Writes ``actions.md`` (table, seed, split, commit, checkpoint), ``actions.json`` (every figure and
per-candidate errors), ``errors.png`` (histograms) and ``candidates_<task>.png`` (the top
candidates' action frames drawn on a held-out cloud).
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.data.loader import ComokDataset, LoaderConfig, collate
from comok.data.schema import SampleRecord
from comok.errors import InvalidInputError
from comok.fileio import atomic_write_text
from comok.geometry.numpy_api import inverse
from comok.planning.ordering import order_candidates
from comok.planning.refine import refine_candidates
from comok.policy.checkpoint import LoadedPolicy
from comok.policy.predict import predict_batch
from comok.policy.sampler import HEAD_RANKINGS, SamplerConfig
from comok.sensors import PointCloud

SPARSE = ("mug_on_rack", "cable_insertion")
DENSE = ("grasp", "stable_placement")
PLACEMENT = "stable_placement"
ROT_WEIGHT = 0.1  # [m / rad] in the closest-chain distance
ERROR_KEYS = ("t_mm", "r_deg", "realised_t_mm", "realised_r_deg", "keypoint_t_mm", "keypoint_r_deg")


@dataclass(frozen=True)
class EvalConfig:
    """Attributes: scenes per task; candidates per scene; check: candidates executed per scene
    (dense tasks); steps: sampler steps; eta: the sampler's fresh-noise share; ranking: the
    sampler's ranking score (:data:`~comok.policy.sampler.RANKINGS`); seed;
    execute_sparse: also execute the top candidate of the sparse tasks and pour; grasp_check: also
    the valid ratio and top-1 success in checked order
    (:func:`~comok.planning.ordering.order_candidates`); refine: also the valid ratios of the
    candidates refined on the cloud (:mod:`comok.planning.refine`), which the checked order then uses."""

    scenes: int = 20
    candidates: int = 32
    check: int = 8
    steps: int = 8
    eta: float = SamplerConfig.eta
    ranking: str = SamplerConfig.ranking
    seed: int = 0
    execute_sparse: bool = True
    grasp_check: bool = True
    refine: bool = True

    def __post_init__(self) -> None:
        for key in ("scenes", "candidates", "check", "steps"):
            if not isinstance(getattr(self, key), int) or getattr(self, key) < 1:
                raise InvalidInputError(f"eval.{key}", f"must be an integer >= 1, got {getattr(self, key)!r}")


def rotation_angle_deg(Ra: NDArray[np.float64], Rb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Geodesic angle [deg] between rotations ``(..., 3, 3)``."""
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    angle: NDArray[np.float64] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return angle


def _closest(targets: NDArray[np.float64], T: NDArray[np.float64]) -> tuple[float, float]:
    """``(t [mm], angle [deg])`` of pose ``T`` to the closest of ``targets (G, 4, 4)``, the closest
    minimising ``t + ROT_WEIGHT * angle``; ``T`` is one pose ``(4, 4)`` or one per target ``(G, 4, 4)``."""
    t = np.linalg.norm(targets[:, :3, 3] - T[..., :3, 3], axis=-1)
    r = rotation_angle_deg(targets[:, :3, :3], np.broadcast_to(T[..., :3, :3], targets[:, :3, :3].shape))
    g = int(np.argmin(t + ROT_WEIGHT * np.radians(r)))
    return 1000 * float(t[g]), float(r[g])


def closest_errors(candidates: Sequence[ActionChain], truth: Sequence[ActionChain]) -> dict[str, NDArray[np.float64]]:
    """Per candidate: action, realised and keypoint errors to the closest ground-truth chain (see
    the module docstring); ``keypoint``: the last stage's ``T_affordance`` against the true ones."""
    goal = np.stack([c.stages[-1].T_action_seq[-1] for c in truth])  # (G, 4, 4)
    aff = np.stack([c.stages[-1].T_affordance for c in truth])
    out: dict[str, list[float]] = {k: [] for k in ERROR_KEYS}
    for cand in candidates:
        last = cand.stages[-1]
        T = last.T_action_seq[-1]
        realised = T @ inverse(last.T_affordance) @ aff  # (G, 4, 4): where each true keypoint goes
        figures = (*_closest(goal, T), *_closest(goal, realised), *_closest(aff, last.T_affordance))
        for key, value in zip(ERROR_KEYS, figures, strict=True):
            out[key].append(value)
    return {k: np.asarray(v) for k, v in out.items()}


def summary(values: NDArray[np.float64]) -> dict[str, float]:
    if len(values) == 0:
        return {"mean": math.nan, "median": math.nan, "p90": math.nan}
    return {
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "p90": float(np.percentile(values, 90)),
    }


def executed_once(outcome: dict[int, bool], record: SampleRecord, chain: ActionChain) -> bool:
    """:func:`execute`, remembered in ``outcome`` by the chain's identity."""
    if id(chain) not in outcome:
        outcome[id(chain)] = execute(record, chain)
    return outcome[id(chain)]


def observed_cloud(record: SampleRecord) -> PointCloud:
    """The record's labelled cloud without the robot's own points."""
    return PointCloud(record.points, record.instance, record.names).without_robot()


def placement_criteria_met(record: SampleRecord, chains: Sequence[ActionChain]) -> list[bool]:
    """Per candidate: whether its placement meets the paper's three criteria in the record's scene
    (:func:`comok.worlds.tasks.stable_placement.placement_criteria`, no physics)."""
    return [failed is None for failed in placement_failures(record, chains)]


def placement_failures(record: SampleRecord, chains: Sequence[ActionChain]) -> list[str | None]:
    """Per candidate: the first of the three criteria its placement fails in the record's scene
    (:func:`comok.worlds.tasks.stable_placement.criterion_failed`), None where it meets them."""
    from comok.worlds.tasks import sample_scene
    from comok.worlds.tasks.stable_placement import criterion_failed, placement_criteria

    scene = sample_scene(record.task, record.seed, record.split)
    scratch = scene.world.scratch()
    return [criterion_failed(placement_criteria(scene, c, scratch)) for c in chains]


def execute(record: SampleRecord, chain: ActionChain) -> bool:
    """Run ``chain`` in the record's scene (rebuilt from task, seed and split) and check success."""
    from comok.worlds.tasks import run_expert, sample_scene

    scene = sample_scene(record.task, record.seed, record.split)
    return bool(run_expert(scene, chain))


def eval_dataset(
    policy: LoadedPolicy, data: str | Path | Sequence[str | Path], split: str
) -> tuple[ComokDataset, list[str]]:
    """The unaugmented ``split`` samples of ``data`` in the policy's stage layout, and the tasks
    among them (sorted); an error naming the fix when there are none."""
    dataset = ComokDataset(data, LoaderConfig(splits=(split,), augment=None, s_max=policy.model.cfg.s_max))
    if len(dataset) == 0:
        raise InvalidInputError(str(data), f"no {split} samples with labels", "generate them with `comok generate`")
    return dataset, sorted({dataset.meta(i)["task"] for i in range(len(dataset))})


def task_indices(dataset: ComokDataset, task: str, scenes: int, objects: Sequence[str] | None = None) -> list[int]:
    """The first ``scenes`` sample indices of ``task``; with ``objects``, of its scenes about one of
    them (:func:`comok.data.schema.scene_object`)."""
    wanted = set(objects or ())
    picked = [
        i
        for i in range(len(dataset))
        if dataset.meta(i)["task"] == task and (not wanted or dataset.scene_object(i) in wanted)
    ]
    return picked[:scenes]


def evaluate_actions(
    policy: LoadedPolicy,
    data: str | Path | Sequence[str | Path],
    out: str | Path,
    cfg: EvalConfig | None = None,
    split: str = "heldout",
    tasks: Sequence[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate ``policy`` on ``split`` samples of ``data``; writes the report into ``out``."""
    cfg = cfg or EvalConfig()
    dataset, present = eval_dataset(policy, data, split)
    wanted = [t for t in (tasks or present) if t in present]
    sampler = SamplerConfig(num_candidates=cfg.candidates, steps=cfg.steps, eta=cfg.eta, ranking=cfg.ranking)
    results: dict[str, Any] = {}
    plots: dict[str, Any] = {}
    for task in wanted:
        indices = task_indices(dataset, task, cfg.scenes)
        results[task] = evaluate_task(policy, dataset, task, indices, cfg, sampler, progress, plots)
    report = {
        "checkpoint": str(policy.path),
        "step": policy.config.get("step"),
        "split": split,
        "seed": cfg.seed,
        "config": cfg.__dict__,
        "commit": git_commit(),
        "ranking_head": ranking_head(policy, cfg.ranking),
        "tasks": results,
    }
    write_report(Path(out), report, plots)
    return report


def ranking_head(policy: LoadedPolicy, ranking: str) -> list[str]:
    """The tasks whose candidates the policy's ranking head orders under ``ranking``."""
    if policy.ranker is None or ranking not in HEAD_RANKINGS:
        return []
    return list(policy.ranker.tasks)


def evaluate_task(
    policy: LoadedPolicy,
    dataset: ComokDataset,
    task: str,
    indices: Sequence[int],
    cfg: EvalConfig,
    sampler: SamplerConfig,
    progress: bool,
    plots: dict[str, Any],
) -> dict[str, Any]:
    from tqdm import tqdm

    errors: dict[str, list[float]] = {}
    n = dict.fromkeys(("top", "executed", "top_gc", "criteria", "criteria_refined", "judged"), 0)
    dense = ("scenes", "checked", "valid", "refined", "valid_gc")
    by_object: dict[str, dict[str, int]] = {}  # object -> its scenes' dense counts (the task's: their sums)
    criteria_failures: dict[str, dict[str, int]] = {}  # object -> its placements' counts by failed criterion
    for k, i in enumerate(tqdm(indices, desc=f"eval {task}", disable=not progress)):
        record = dataset.record(i)
        batch = collate([dataset[i]])
        gen = torch.Generator().manual_seed(cfg.seed * 100_003 + i)
        chains = predict_batch(policy, batch, [record.stage_manipulated], sampler, gen)[0]
        if k == 0:
            plots[task] = (record, chains[:8])
        if task in SPARSE:
            for key, v in closest_errors(chains, record.chains).items():
                errors.setdefault(key, []).extend(v.tolist())
        if task not in DENSE and not cfg.execute_sparse:
            continue  # the errors are all there is to measure
        cloud = observed_cloud(record)
        refined = refine_candidates(chains, cloud, record.stage_env) if cfg.refine else chains
        outcome: dict[int, bool] = {}  # id(chain) -> valid, so a chain in several orders runs once
        if task == PLACEMENT:
            failed = placement_failures(record, chains)
            ok = [f is None for f in failed]
            n["criteria"], n["judged"] = n["criteria"] + sum(ok), n["judged"] + len(ok)
            counts = criteria_failures.setdefault(dataset.scene_object(i), {})
            for key in (f or "met" for f in failed):
                counts[key] = counts.get(key, 0) + 1
            n["criteria_refined"] += sum(placement_criteria_met(record, refined)) if cfg.refine else 0
        ordered = order_candidates(refined, cloud, record.stage_env).chains if cfg.grasp_check else []
        if task in DENSE:
            ok = [executed_once(outcome, record, c) for c in chains[: cfg.check]]  # the top in rank order
            per = by_object.setdefault(dataset.scene_object(i), dict.fromkeys(dense, 0))
            per["scenes"] += 1
            per["checked"] += len(ok)
            per["valid"] += sum(ok)
            n["top"], n["executed"] = n["top"] + int(ok[0]), n["executed"] + 1
            if cfg.refine:
                per["refined"] += sum(executed_once(outcome, record, c) for c in refined[: cfg.check])
            if cfg.grasp_check:
                ok = [executed_once(outcome, record, c) for c in ordered[: cfg.check]]
                per["valid_gc"] += sum(ok)
                n["top_gc"] += int(ok[0])
        elif cfg.execute_sparse:
            n["top"], n["executed"] = n["top"] + int(executed_once(outcome, record, chains[0])), n["executed"] + 1
            if cfg.grasp_check:
                n["top_gc"] += int(executed_once(outcome, record, ordered[0]))
    result: dict[str, Any] = {"scenes": len(indices), "candidates": cfg.candidates}
    for key, values in errors.items():
        result[key] = summary(np.asarray(values))
    result["raw"] = dict(errors)
    if task in DENSE:
        total = {key: sum(c[key] for c in by_object.values()) for key in dense}
        result.update(ratios(total, cfg), checked=total["checked"])
        result["valid_by_object"] = {
            name: {"scenes": c["scenes"], **ratios(c, cfg)} for name, c in sorted(by_object.items())
        }
    if n["judged"]:
        result["valid_ratio_criteria"] = n["criteria"] / n["judged"]
        if cfg.refine:
            result["valid_ratio_criteria_refined"] = n["criteria_refined"] / n["judged"]
        result["judged"] = n["judged"]
        result["criteria_by_object"] = dict(sorted(criteria_failures.items()))
    if n["executed"]:
        result["top1_success"] = n["top"] / n["executed"]
        if cfg.grasp_check:
            result["top1_success_checked"] = n["top_gc"] / n["executed"]
    return result


def ratios(counts: dict[str, int], cfg: EvalConfig) -> dict[str, float]:
    """The valid ratios of one object's executed candidates: as the network gives them, refined
    and in checked order (the last two when ``cfg`` computes them)."""
    out = {"valid_ratio": counts["valid"] / max(counts["checked"], 1)}
    if cfg.refine:
        out["valid_ratio_refined"] = counts["refined"] / max(counts["checked"], 1)
    if cfg.grasp_check:
        out["valid_ratio_checked"] = counts["valid_gc"] / max(counts["checked"], 1)
    return out


def record_meta_texts(record: SampleRecord) -> str:
    return f"{record.task} seed {record.seed} ({record.split})"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return ""


def write_report(out: Path, report: dict[str, Any], plots: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Generated action distribution (held-out instances)",
        "",
        f"checkpoint `{report['checkpoint']}` (step {report['step']}), split {report['split']}, "
        f"seed {report['seed']}, commit `{report['commit'][:10]}`, config `{json.dumps(report['config'])}`; "
        f"ranked by the ranking head: {', '.join(report.get('ranking_head', [])) or 'none'}",
        "",
        "| task | scenes | t err median [mm] | t mean | t p90 | rot err median [deg] | rot mean | rot p90 "
        "| realised t median [mm] | realised rot median [deg] | keypoint t median [mm] | keypoint rot median [deg] "
        "| valid, three criteria | three criteria, refined | valid ratio | valid, refined | valid, checked order "
        "| top-1 success | top-1, checked order |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def fmt(x: Any, spec: str = ".1f") -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)

    for task, r in report["tasks"].items():
        t, rot = r.get("t_mm", {}), r.get("r_deg", {})
        rt, rr = r.get("realised_t_mm", {}), r.get("realised_r_deg", {})
        kt, kr = r.get("keypoint_t_mm", {}), r.get("keypoint_r_deg", {})
        vr, top, vg = r.get("valid_ratio"), r.get("top1_success"), r.get("valid_ratio_checked")
        top_gc, vc = r.get("top1_success_checked"), r.get("valid_ratio_criteria")
        vcr, vref = r.get("valid_ratio_criteria_refined"), r.get("valid_ratio_refined")
        lines.append(
            f"| {task} | {r['scenes']} | {fmt(t.get('median'))} | {fmt(t.get('mean'))} | {fmt(t.get('p90'))} "
            f"| {fmt(rot.get('median'))} | {fmt(rot.get('mean'))} | {fmt(rot.get('p90'))} "
            f"| {fmt(rt.get('median'))} | {fmt(rr.get('median'))} | {fmt(kt.get('median'))} | {fmt(kr.get('median'))} "
            f"| {pct(vc)} | {pct(vcr)} | {pct(vr)} | {pct(vref)} | {pct(vg)} "
            f"| {pct(top)} | {pct(top_gc)} |"
        )
    lines += [
        "",
        "Errors are to the closest ground-truth chain at the last frame of the last stage; realised = the",
        "candidate's object motion applied to the true keypoint; keypoint = the last stage's predicted",
        "T_affordance against the true ones. Three criteria (placement, every candidate, no physics): the",
        "object moved by the candidate's object motion stands on a stable frame within 1 cm of the table",
        "and 15 deg of upright, penetrating no obstacle. Valid ratio: executed candidates passing the task's physics",
        "check, the first in the policy's rank order (its ranking head's, for the tasks named above), as the",
        "network gives them; refined: the same candidates",
        "refined on the observed cloud (grasps moved to the nearest clear grasp, placements levelled, set on",
        "the table and moved off obstacles); checked order: the first in the order `comok predict` writes",
        "them (refined, then grasp clearance on the cloud, held objects moved through their o_env behind,",
        "releases into another object last); top-1: the executed first candidate, network or checked order.",
        "",
    ]
    objects = [
        (task, name, c) for task, r in report["tasks"].items() for name, c in r.get("valid_by_object", {}).items()
    ]
    if objects:
        lines += [
            "Valid ratios by the object a scene is about (a grasp's object, a placement's moved object):",
            "",
            "| task | object | scenes | valid ratio | valid, refined | valid, checked order |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {task} | {name} | {c['scenes']} | {pct(c.get('valid_ratio'))} | {pct(c.get('valid_ratio_refined'))} "
            f"| {pct(c.get('valid_ratio_checked'))} |"
            for task, name, c in objects
        ]
        lines.append("")
    lines += criteria_table(report)
    lines += ["![errors](errors.png)", ""]
    atomic_write_text(out / "actions.md", "\n".join(lines))
    atomic_write_text(out / "actions.json", json.dumps(report, indent=1, sort_keys=True) + "\n")
    plot_errors(out / "errors.png", report)
    for task, (record, chains) in plots.items():
        plot_candidates(out / f"candidates_{task}.png", record, chains)


def pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def criteria_table(report: dict[str, Any]) -> list[str]:
    """Markdown lines: where a placement's candidates fail the three criteria, by the moved object
    (the first criterion each fails, :data:`comok.worlds.tasks.stable_placement.CRITERIA_FAILURES`)."""
    from comok.worlds.tasks.stable_placement import CRITERIA_FAILURES

    by_object = report["tasks"].get(PLACEMENT, {}).get("criteria_by_object")
    if not by_object:
        return []
    lines = [
        "Placement candidates by the first of the three criteria they fail (every candidate, no physics):",
        "",
        "| object | candidates | met | " + " | ".join(CRITERIA_FAILURES) + " |",
        "|---|---|---|" + "---|" * len(CRITERIA_FAILURES),
    ]
    for name, counts in by_object.items():
        total = sum(counts.values())
        cells = [pct(counts.get(key, 0) / total) for key in ("met", *CRITERIA_FAILURES)]
        lines.append(f"| {name} | {total} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def plot_errors(path: Path, report: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sparse = [t for t in report["tasks"] if "raw" in report["tasks"][t] and report["tasks"][t]["raw"]]
    fig, axes = plt.subplots(max(len(sparse), 1), 2, figsize=(9, 3 * max(len(sparse), 1)), squeeze=False)
    for row, task in enumerate(sparse):
        raw = report["tasks"][task]["raw"]
        axes[row, 0].hist(raw["t_mm"], bins=30, color="tab:blue")
        axes[row, 0].set_xlabel("translation error [mm]")
        axes[row, 0].set_title(task)
        axes[row, 1].hist(raw["r_deg"], bins=30, color="tab:orange")
        axes[row, 1].set_xlabel("rotation error [deg]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_candidates(path: Path, record: SampleRecord, chains: Sequence[ActionChain]) -> None:
    from comok.worlds.render import plot_cloud

    frames = [c.stages[-1].T_action_seq[-1] for c in chains]
    frames += [c.stages[0].T_action_seq[-1] for c in chains if len(c.stages) > 1]
    cloud = PointCloud(record.points, record.instance, record.names)
    plot_cloud(path, cloud, frames, f"{record_meta_texts(record)}: top {len(chains)} candidates", axis_length=0.03)


def merge_reports(folders: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """One report from several ``comok eval actions`` folders (e.g. tasks evaluated in parallel
    processes): tasks are combined, the candidate pictures copied."""
    import shutil

    reports = [json.loads((Path(f) / "actions.json").read_text("utf-8")) for f in folders]
    tasks = {t: {**r, "config": rep["config"]} for rep in reports for t, r in rep["tasks"].items()}
    configs = {json.dumps(rep["config"], sort_keys=True) for rep in reports}
    config = reports[0]["config"] if len(configs) == 1 else "per task, see actions.json"
    merged = {**reports[0], "config": config, "tasks": tasks}
    write_report(Path(out), merged, {})
    for f in folders:
        for png in Path(f).glob("candidates_*.png"):
            shutil.copy2(png, Path(out) / png.name)
    return merged
