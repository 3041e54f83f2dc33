"""The traced pose network: bitwise the eager network's output, made only for warm inference calls,
and never used with weights it was not traced with."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from comok.policy import tracing
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy, PolicyInputs
from tests.policy.synthetic import TINY, random_inputs, randomise_output_layer
from tests.policy.test_model import poses


def fresh(cfg: PolicyConfig = TINY) -> ComokPolicy:
    torch.manual_seed(0)
    m = ComokPolicy(cfg).eval()
    randomise_output_layer(m)
    return m


def states(m: ComokPolicy, x: PolicyInputs, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    memory = m.encode(x)
    return m.pose_states(memory, m.into_seen(memory, T), s)


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("stage_mask", [False, True])  # True: the cross-attention mask is traced too
def test_traced_network_is_bitwise_the_eager_one(batch: int, stage_mask: bool) -> None:
    """The pose states, and a reverse step's clean estimate with them, traced and eager."""
    m, x = fresh(replace(TINY, stage_attention_mask=stage_mask)), random_inputs(batch)
    T, s = poses()
    T, s = T[:batch], s[:batch]
    with torch.inference_mode():
        memory = m.encode(x)
        tracing.ENABLED = False
        try:
            eager = states(m, x, T, s)
            eager_step = m.estimate_states(memory, T, s)
        finally:
            tracing.ENABLED = True
        outs = [states(m, x, T, s) for _ in range(tracing.WARMUP + 2)]
        steps = [m.estimate_states(memory, T, s) for _ in range(tracing.WARMUP + 2)]
    assert len(m.traces.traces) == 2  # the states alone, and with the read-out
    for out in outs:
        assert torch.equal(out, eager)
    for T0, h in steps:
        assert torch.equal(T0, eager_step[0]) and torch.equal(h, eager_step[1])


def test_no_trace_before_warm_up_nor_with_gradients_or_in_training() -> None:
    m, x = fresh(), random_inputs()
    T, s = poses()
    with torch.no_grad():
        for _ in range(tracing.WARMUP - 1):
            states(m, x, T, s)
    assert not m.traces.traces
    for _ in range(tracing.WARMUP + 1):
        states(m, x, T, s).sum().backward()  # type: ignore[no-untyped-call]
    m.train()
    with torch.no_grad():
        for _ in range(tracing.WARMUP + 1):
            states(m, x, T, s)
    assert not m.traces.traces


def test_new_weights_are_traced_again_and_copies_start_empty() -> None:
    m, x = fresh(), random_inputs()
    T, s = poses()
    with torch.no_grad():
        for _ in range(tracing.WARMUP + 1):
            states(m, x, T, s)
        assert len(m.traces.traces) == 1
        m.decoder[0].mlp[0].weight.mul_(1.5)  # an in-place update, as an optimizer step makes
        tracing.ENABLED = False
        try:
            eager = states(m, x, T, s)
        finally:
            tracing.ENABLED = True
        for _ in range(tracing.WARMUP + 1):
            out = states(m, x, T, s)
    assert len(m.traces.traces) == 2
    assert torch.equal(out, eager)
    assert not copy.deepcopy(m).traces.traces
