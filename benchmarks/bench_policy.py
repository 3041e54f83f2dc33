"""Policy speed and memory: training throughput, sampling latency, peak memory, in one run.

Run: ``.venv/bin/python benchmarks/bench_policy.py [--model DIR] [--threads 2] [--steps 8 12]``.

- training throughput [samples/s]: optimizer steps (forward, backward, AdamW) of the model on a
  batch shaped like real data (``--batch`` scenes of 4096 points, a mug-on-rack layout, 4 noise
  draws each); the token grouping, done by the data workers, is timed separately per sample;
- sampling latency [ms]: encode the scene once, then 32 candidates of a 2-stage chain (gripper
  stage with 2 frames, object stage with 3) through the reverse steps, ranked. First the default
  sampling of a mug-on-rack scene (8 steps, ``ranking="auto"``: the model's ranking head for that
  task, which reads the last step's states, else the renoise pass); then ``--steps`` reverse steps
  (default: the sampler's default, 8, and 12) plus the renoise ranking pass (all its levels in one
  call), what a task without a head costs; and the default step count ranked by the last step
  (no ranking pass, :mod:`comok.policy.sampler`); median, 90th percentile and minimum over
  ``--repeats``;
- where a sampling's time goes [ms], each part timed alone (medians over ``--repeats``): the
  scene encoding (with the held objects when the model has ranking heads, as the sampler does),
  one network call of the reverse process (32 chains), the renoise ranking pass and the ranking
  head given the last step's states, so that a sampling takes about ``encode + steps * step +
  ranking`` (or ``+ head``) plus the sampler's own pose arithmetic;
- the default sampling again in ``--rounds`` rounds, each after a reading of the machine's speed
  (below), so that the latency can be read against the speed the machine had in the same
  seconds;
- peak memory: the process's peak resident set size [MiB] (``ru_maxrss``);
- the machine's speed at the time, so that runs on different days can be compared (a shared
  machine's speed varies by a third and more within an hour): the throughput of a matmul shaped
  like the decoder's (192 x 128 by 128 x 128) [GFLOP/s] and the time of one small elementwise
  operation (an add of 192 x 6 numbers) [us], the two costs a sampling is made of, measured
  before and after everything else.

Weights: ``--model`` (default: the shipped model when present, else a fresh network of the
default configuration; speed does not depend on the weights). The scene (``--scene``): random
points in a mug-on-rack layout (default), or a real one, held-out mug-on-rack scene 0 generated in
the simulator, whose pose patches find more points near the poses (a costlier look-up). Writes
``benchmarks/results/policy.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from comok.fileio import atomic_write_text
from comok.policy.config import PolicyConfig
from comok.policy.diffusion import NoiseSchedule, sample_prior
from comok.policy.model import ComokPolicy, PolicyInputs
from comok.policy.objective import denoising_loss
from comok.policy.pointcloud import make_grouping
from comok.policy.ranker import LastStep, Ranker, read_level
from comok.policy.sampler import SamplerConfig, ranking_score, real_slots, sample_candidates

RESULTS = Path(__file__).parent / "results" / "policy.json"
DEFAULT_MODEL = Path(__file__).parents[1] / "src" / "comok" / "policy" / "default"
TASK = "mug_on_rack"
"""The task of the benchmark's scene (its layout is a mug-on-rack chain)."""


def synthetic_inputs(B: int, P: int, cfg: PolicyConfig, gen: torch.Generator) -> PolicyInputs:
    """A batch shaped like a mug-on-rack scene: stage 0 gripper (2 frames), stage 1 object (3)."""
    S, K = cfg.s_max, cfg.k_max
    points = torch.rand(B, P, 3, generator=gen) * 2 - 1
    man = torch.zeros(B, S, P, dtype=torch.bool)
    env = torch.zeros(B, S, P, dtype=torch.bool)
    man[:, 1, : P // 6] = True  # the mug
    env[:, 0, : P // 6] = True
    env[:, 1, P // 6 : P // 2] = True  # the rack
    frame_mask = torch.zeros(B, S, K, dtype=torch.bool)
    frame_mask[:, 0, :2] = True
    frame_mask[:, 1, :3] = True
    return PolicyInputs(
        points=points,
        point_mask=torch.ones(B, P, dtype=torch.bool),
        manipulated=man,
        env=env,
        task_text=torch.randn(B, cfg.text_dim, generator=gen),
        stage_text=torch.randn(B, S, cfg.text_dim, generator=gen),
        stage_mask=torch.tensor([True, True] + [False] * (S - 2)).expand(B, S),
        frame_mask=frame_mask,
        is_gripper=torch.tensor([True] + [False] * (S - 1)).expand(B, S),
        deformable=torch.zeros(B, S, dtype=torch.bool),
    )


def heldout_inputs(policy: Any, seed: int) -> PolicyInputs:
    """A real mug-on-rack scene: held-out scene ``seed`` generated into a scratch dataset (the
    default cameras' cloud, 4096 points) and read back as the evaluator reads it."""
    import tempfile

    from comok.data.generate import generate
    from comok.data.loader import ComokDataset, LoaderConfig, collate
    from comok.policy.objective import inputs_from_batch

    with tempfile.TemporaryDirectory() as tmp:
        generate(TASK, "heldout", 1, Path(tmp) / "data", seed=seed, progress=False)
        dataset = ComokDataset(
            Path(tmp) / "data", LoaderConfig(splits=("heldout",), augment=None, s_max=policy.model.cfg.s_max)
        )
        return inputs_from_batch(collate([dataset[0]]), policy.texts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="model folder (default: shipped model)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--train-steps", type=int, default=10)
    default_steps = [SamplerConfig().steps, 12]
    parser.add_argument("--steps", type=int, nargs="+", default=default_steps, help="sampler steps (each)")
    parser.add_argument("--candidates", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument(
        "--rounds", type=int, default=5, help="rounds of the default sampling, each after a speed reading"
    )
    parser.add_argument(
        "--scene",
        choices=("synthetic", "heldout"),
        default="synthetic",
        help="the sampled scene: random points in a mug-on-rack layout (default), or a generated held-out "
        "mug-on-rack scene (needs the shipped model and the sim extra)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"results file (default {RESULTS})")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    speed_before = machine_speed()

    model_dir = args.model or (DEFAULT_MODEL if (DEFAULT_MODEL / "config.json").is_file() else None)
    policy = None
    if model_dir is not None:
        from comok.policy.checkpoint import load_policy

        policy = load_policy(model_dir)
        model, ranker = policy.model, policy.ranker
    else:
        model, ranker = ComokPolicy(PolicyConfig()), None
    if args.scene == "heldout" and policy is None:
        parser.error("--scene heldout needs a model folder (its text cache embeds the scene's sentences)")
    # generated first, so that nothing of the simulator's work overlaps the timings
    real = heldout_inputs(policy, 0) if args.scene == "heldout" else None
    cfg = model.cfg
    P = 4096

    # grouping (data-worker side), per sample
    x = synthetic_inputs(args.batch, P, cfg, gen)
    start = time.perf_counter()
    x.grouping = make_grouping(cfg, x.points, x.point_mask, x.regions)
    grouping_ms = 1000 * (time.perf_counter() - start) / args.batch

    # training throughput
    model.train()
    T0 = torch.eye(4).expand(args.batch, cfg.num_pose_tokens, 4, 4).clone()
    T0[..., :3, 3] = torch.randn(args.batch, cfg.num_pose_tokens, 3, generator=gen) * 0.3
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    schedule = NoiseSchedule.for_policy(cfg)
    times = []
    for _ in range(args.train_steps + 2):
        t = time.perf_counter()
        loss, _ = denoising_loss(model, x, T0, schedule, 4, gen)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        times.append(time.perf_counter() - t)
    step_s = statistics.median(times[2:])

    # sampling latency
    model.eval()
    one = synthetic_inputs(1, P, cfg, gen) if real is None else real
    sampling = []
    # the default sampling of a mug-on-rack scene, every step count ranked by renoise, and the
    # default step count ranked by the last step
    head = None if ranker is None else ranker.head_of(TASK)
    by_head = head is not None and head.cfg.read_steps == SamplerConfig.steps  # no ranking call
    runs = [(SamplerConfig.steps, "auto")]
    runs += [(steps, "renoise") for steps in args.steps] + [(SamplerConfig.steps, "last_step")]
    for steps, ranking in runs:
        sampler = SamplerConfig(num_candidates=args.candidates, steps=steps, ranking=ranking)
        lat = sorted(timed_ms(lambda c=sampler: sample_candidates(model, one, c, gen, ranker, [TASK]), args.repeats))
        renoised = ranking == "renoise" or (ranking == "auto" and not by_head)
        sampling.append(
            {
                "candidates": args.candidates,
                "steps": steps,
                "ranking": ranking + (" (head)" if ranking == "auto" and by_head else ""),
                "task": TASK,
                "network_calls": steps + int(renoised and bool(sampler.rank_levels)) + 1,  # + the encoder
                "median_ms": statistics.median(lat),
                "p90_ms": lat[int(0.9 * (len(lat) - 1))],
                "min_ms": lat[0],  # what the machine gives when nothing else slows it
            }
        )
    parts = sampling_parts(model, ranker, one, args.candidates, args.repeats, gen)
    default = SamplerConfig(num_candidates=args.candidates)
    rounds = []
    for _ in range(args.rounds):
        speed = machine_speed(500)
        lat = timed_ms(lambda: sample_candidates(model, one, default, gen, ranker, [TASK]), args.repeats)
        rounds.append({**speed, "median_ms": statistics.median(lat), "min_ms": min(lat)})
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    results: dict[str, Any] = {
        "machine": platform.machine(),
        "threads": args.threads,
        "commit": commit,
        "model": str(model_dir) if model_dir else "fresh default config",
        "scene": args.scene,
        "parameters": sum(p.numel() for p in model.parameters()),
        "train_batch": args.batch,
        "train_step_s": step_s,
        "train_samples_per_s": args.batch / step_s,
        "grouping_ms_per_sample": grouping_ms,
        "sampling": sampling,
        "sampling_parts_ms": parts,
        "sampling_rounds": rounds,
        "machine_speed": {"before": speed_before, "after": machine_speed()},
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    print(json.dumps(results, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(results, indent=1) + "\n")


@torch.inference_mode()
def machine_speed(repeats: int = 2000) -> dict[str, float]:
    """Decoder-shaped matmul throughput [GFLOP/s] and one small elementwise op [us], medians of
    ten rounds of ``repeats`` calls each."""
    x, w, small = torch.randn(192, 128), torch.randn(128, 128), torch.randn(192, 6)
    gflops, op_us = [], []
    for _ in range(10):
        t = time.perf_counter()
        for _ in range(repeats):
            x @ w
        gflops.append(repeats * 2 * 192 * 128 * 128 / (time.perf_counter() - t) / 1e9)
        t = time.perf_counter()
        for _ in range(repeats):
            small + small
        op_us.append(1e6 * (time.perf_counter() - t) / repeats)
    return {"matmul_gflops": statistics.median(gflops), "small_op_us": statistics.median(op_us)}


@torch.inference_mode()
def sampling_parts(
    model: ComokPolicy, ranker: Ranker | None, one: PolicyInputs, candidates: int, repeats: int, gen: torch.Generator
) -> dict[str, float]:
    """Median [ms] of the encoding, one reverse-process network call, the renoise ranking pass
    and, with a head for the benchmark's task, the head given the last step's states."""
    schedule = NoiseSchedule.for_policy(model.cfg)
    moved = ranker is not None and ranker.moved  # the sampler encodes the held objects for the heads
    slots, compact = real_slots(model.encode(one, moved=moved))
    T = sample_prior((1, candidates, len(slots)), schedule, gen)
    s = torch.full((1, candidates), 0.1)
    parts: dict[str, Callable[[], object]] = {
        "encode": lambda: model.encode(one, moved=moved),
        "step": lambda: model.estimate(compact, T, s),
        "ranking": lambda: ranking_score(model, compact, T, schedule, SamplerConfig().rank_levels, gen),
    }
    head = None if ranker is None else ranker.head_of(TASK)
    if ranker is not None and head is not None:
        level = read_level(model, head.cfg.read_steps)
        last = LastStep(level, model.estimate_states(compact, T, torch.full((1, candidates), level))[1])
        parts["head"] = lambda: ranker.scores(model, compact, T, [TASK], last)
    return {name: statistics.median(timed_ms(fn, repeats)) for name, fn in parts.items()}


def timed_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> list[float]:
    """Wall-clock times [ms] of ``repeats`` calls of ``fn``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t))
    return times


if __name__ == "__main__":
    main()
