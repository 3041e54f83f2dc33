"""Overall execution (the paper's "Statistic of the Overall Execution"): N held-out episodes per
task, each the full loop with the arm (:func:`comok.execution.episode.run_episode`).

Run: ``.venv/bin/python benchmarks/bench_execution.py [--episodes 50] [--source policy|expert]
[--tasks ...] [--model DIR] [--eta E] [--enough K] [--no-grasp-check]
[--no-place-check] [--no-env-check] [--closed-loop] [--no-search] [--no-refine] [--regrasps N]
[--regions labels|grounding]``.

Per task: success rate, the failure taxonomy (no candidate planned: ``unreachable`` /
``in_collision`` / ``no_path``; executed but the check failed: ``grasp_slip`` when a held object
had left the hand, else ``task_failed``) and the median
wall time of each step of the loop (perception, sampling, IK, planning, execution). Scenes are
held-out seeds ``--first-seed`` .. ``+ episodes - 1``. With ``--closed-loop`` the table also
gives, over the episodes that took a second look, the median distance [mm] of the held object
from where the hand should have carried it (``carried``) and from where the tracking put it
(``tracked``), both against the simulator's true pose. ``searched / reached / succeeded``: episodes
in which a held stage's last move stopped short and the executor searched
(:mod:`comok.execution.search`), searches that then reached the target, and searched episodes
that succeeded. ``regrasped / succeeded``: episodes whose first grasp closed on nothing and that
looked and planned again (``EpisodeConfig.regrasps``), and how many of them succeeded. Every
finished episode is appended to ``benchmarks/results/execution_<source>.jsonl`` at once, and a rerun skips what is there
(resumable; ``--fresh`` starts over). Writes ``execution_<source>.json``, ``.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from comok.execution.episode import OUTCOMES, REGION_SOURCES, TIMING_KEYS, EpisodeConfig, run_episode
from comok.execution.search import SearchConfig
from comok.fileio import atomic_write_text
from comok.planning.refine import RefineConfig
from comok.tasks import TASK_NAMES

RESULTS = Path(__file__).parent / "results"
TARGETS = {"grasp": 0.8, "stable_placement": 0.9, "cable_insertion": 0.8, "mug_on_rack": 0.9, "pour": 0.8}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"


def load_done(path: Path) -> list[dict[str, Any]]:
    """Episode records already in the JSON-lines file (a torn last line is dropped)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text("utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def summarise(rows: Sequence[dict[str, Any]], tasks: Sequence[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for task in tasks:
        mine = [r for r in rows if r["task"] == task]
        if not mine:
            continue
        counts = {k: sum(r["outcome"] == k for r in mine) for k in OUTCOMES}
        out[task] = {
            "episodes": len(mine),
            "success_rate": counts["success"] / len(mine),
            "outcomes": counts,
            "target": TARGETS[task],
            "median_seconds": {k: statistics.median(r["timings"][k] for r in mine) for k in TIMING_KEYS},
            "failed_seeds": [r["seed"] for r in mine if r["outcome"] != "success"],
        }
        searches = [sr for r in mine for sr in r.get("searches", [])]
        out[task]["searches"] = {
            "episodes": sum(bool(r.get("searches")) for r in mine),
            "reached": sum(sr["reached"] is not None for sr in searches),
            "succeeded": sum(bool(r.get("searches")) and r["success"] for r in mine),
        }
        out[task]["regrasped"] = {
            "episodes": sum(r.get("regrasps", 0) > 0 for r in mine),
            "succeeded": sum(r.get("regrasps", 0) > 0 and r["success"] for r in mine),
        }
        looks = [t for r in mine for t in r.get("tracking", []) if "tracked_error_mm" in t]
        if looks:
            out[task]["tracking"] = {
                "looks": len(looks),
                "trusted": sum(t["trusted"] for t in looks),
                "carried_error_mm": statistics.median(t["carried_error_mm"] for t in looks),
                "tracked_error_mm": statistics.median(t["tracked_error_mm"] for t in looks),
            }
    return out


def markdown(summary: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    head = "| task | episodes | success | target | " + " | ".join(OUTCOMES[1:]) + " | "
    head += (
        " | ".join(f"{k} [s]" for k in TIMING_KEYS)
        + " | held object carried / tracked [mm] | searched / reached / succeeded | regrasped / succeeded |"
    )
    lines = [head, "|" + "---|" * head[1:].count("|")]
    for task, s in summary.items():
        row = [task, str(s["episodes"]), f"{s['success_rate']:.0%}", f"{s['target']:.0%}"]
        row += [str(s["outcomes"][k]) for k in OUTCOMES[1:]]
        row += [f"{s['median_seconds'][k]:.2f}" for k in TIMING_KEYS]
        tr = s.get("tracking")
        row.append("-" if tr is None else f"{tr['carried_error_mm']:.1f} / {tr['tracked_error_mm']:.1f}")
        se = s.get("searches", {"episodes": 0, "reached": 0, "succeeded": 0})
        row.append(f"{se['episodes']} / {se['reached']} / {se['succeeded']}")
        rg = s.get("regrasped", {"episodes": 0, "succeeded": 0})
        row.append(f"{rg['episodes']} / {rg['succeeded']}")
        lines.append("| " + " | ".join(row) + " |")
    return (
        f"# Overall execution ({meta['source']})\n\nHeld-out scenes, seeds {meta['first_seed']}.."
        f"{meta['first_seed'] + meta['episodes'] - 1} per task; commit {meta['commit']}; "
        f"config {json.dumps(meta['config'])}.\nTimes are medians of wall-clock seconds per step of the loop "
        f"on {meta['machine']}.\n\n" + "\n".join(lines) + "\n\n![outcomes](execution_" + meta["source"] + ".png)\n"
    )


def plot(summary: dict[str, dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(summary)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    bottom = [0.0] * len(tasks)
    for outcome in OUTCOMES:
        share = [summary[t]["outcomes"][outcome] / summary[t]["episodes"] for t in tasks]
        ax.bar(tasks, share, bottom=bottom, label=outcome)
        bottom = [b + s for b, s in zip(bottom, share, strict=True)]
    ax.scatter(tasks, [summary[t]["target"] for t in tasks], marker="_", s=400, color="k", label="target")
    ax.set_ylabel("share of episodes")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=list(TASK_NAMES))
    ap.add_argument("--source", choices=("policy", "expert"), default="policy")
    ap.add_argument("--model", help="model or run folder (default: the shipped model)")
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--eta", type=float, default=EpisodeConfig.eta, help="sampler: fresh noise per step, 0 .. 1")
    ap.add_argument("--ranking", default=EpisodeConfig.ranking, help="sampler: the ranking score, renoise or last_step")
    ap.add_argument("--enough", type=int, default=EpisodeConfig.enough, help="feasible plans compared (default 3)")
    ap.add_argument("--no-grasp-check", action="store_true", help="plan candidates in the policy's order only")
    ap.add_argument("--no-place-check", action="store_true", help="do not demote candidates with a blocked release")
    ap.add_argument("--no-env-check", action="store_true", help="do not demote candidates moving through their o_env")
    ap.add_argument("--closed-loop", action="store_true", help="look again at a held object before its stage")
    ap.add_argument("--no-search", action="store_true", help="release where a contact move stopped short")
    ap.add_argument("--no-refine", action="store_true", help="plan the policy's candidates unrefined by the cloud")
    ap.add_argument("--regrasps", type=int, default=EpisodeConfig.regrasps, help="new looks after an empty grasp")
    ap.add_argument(
        "--regions", choices=REGION_SOURCES, default="labels", help="stage regions from labels or grounding"
    )
    ap.add_argument("--fresh", action="store_true", help="ignore the episodes already recorded")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    cfg = EpisodeConfig(
        source=args.source,
        candidates=args.candidates,
        steps=args.steps,
        eta=args.eta,
        ranking=args.ranking,
        enough=args.enough,
        grasp_check=not args.no_grasp_check,
        place_check=not args.no_place_check,
        env_check=not args.no_env_check,
        regions=args.regions,
        closed_loop=args.closed_loop,
        search=None if args.no_search else SearchConfig(),
        regrasps=args.regrasps,
        refine=None if args.no_refine else RefineConfig(),
    )
    policy = None
    if args.source == "policy":
        from comok.policy.checkpoint import load_default_policy, load_policy

        policy = load_policy(args.model) if args.model else load_default_policy()
    log = args.out / f"execution_{args.source}.jsonl"
    if args.fresh and log.exists():
        log.unlink()
    rows = load_done(log)
    done = {(r["task"], r["seed"]) for r in rows}
    todo = [(t, s) for t in args.tasks for s in range(args.first_seed, args.first_seed + args.episodes)]
    todo = [key for key in todo if key not in done]
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a", encoding="utf-8") as fh:
        for task, seed in tqdm(todo, desc=f"episodes ({args.source})", unit="ep"):
            result = run_episode(task, seed, cfg, policy)
            record = result.to_dict()
            rows.append(record)
            fh.write(json.dumps(record) + "\n")
            fh.flush()
    wanted = {(t, s) for t in args.tasks for s in range(args.first_seed, args.first_seed + args.episodes)}
    rows = [r for r in rows if (r["task"], r["seed"]) in wanted]
    summary = summarise(rows, args.tasks)
    meta = {
        "source": args.source,
        "split": cfg.split,
        "episodes": args.episodes,
        "first_seed": args.first_seed,
        "commit": _commit(),
        "model": args.model or ("shipped default" if args.source == "policy" else None),
        "config": {
            "candidates": cfg.candidates,
            "steps": cfg.steps,
            "eta": cfg.eta,
            "ranking": cfg.ranking,
            "max_tries": cfg.max_tries,
            "enough": cfg.enough,
            "grasp_check": cfg.grasp_check,
            "place_check": cfg.place_check,
            "env_check": cfg.env_check,
            "regions": cfg.regions,
            "closed_loop": cfg.closed_loop,
            "search": cfg.search is not None,
            "regrasps": cfg.regrasps,
            "refine": cfg.refine is not None,
        },
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}",
    }
    atomic_write_text(args.out / f"execution_{args.source}.json", json.dumps({**meta, "tasks": summary}, indent=1))
    atomic_write_text(args.out / f"execution_{args.source}.md", markdown(summary, meta))
    plot(summary, args.out / f"execution_{args.source}.png", f"overall execution ({args.source} chains)")
    print(markdown(summary, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
