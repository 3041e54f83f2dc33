"""The decoder stack run as a traced, frozen TorchScript graph where a sampler calls it often.

A reverse step of the sampler is a few hundred small tensor operations (192 pose tokens of 128
numbers at 32 candidates), and on a CPU a third of the decoder's time goes to Python calling them
one by one rather than to the operations themselves. A traced graph
(:func:`torch.jit.trace`, then :func:`torch.jit.freeze`) runs the same operations on the same
kernels from C++, so its outputs are bitwise those of the eager layers; on the 2-core machine of
``benchmarks/bench_policy.py`` it takes a quarter less time per reverse step.

When: only where nothing is differentiated (``torch.no_grad`` or inference mode) and the model is
in eval mode, without ``relative_attention`` (whose pair features the graph does not take); every
other call runs the eager layers. A trace is made for a call signature (the shapes of the pose
tokens, the keys and values and the masks, dtype, device and the weights' versions) once it has
been seen :data:`WARMUP` times, so a one-off prediction never pays for tracing (about half a second
for the default model) and a loop of samplings pays once; at most :data:`MAX_TRACES` are kept.
Changing the weights in place (an optimizer step, ``load_state_dict``) bumps their versions, so a
stale trace is never used. ``ENABLED = False`` turns tracing off.

TorchScript is deprecated in favour of ``torch.compile``, whose CPU backend needs a C++ compiler
at run time and tens of seconds per shape; the pinned torch still traces, and where tracing is
unavailable or fails the eager layers run (the deprecation warnings are silenced for the trace).
"""

from __future__ import annotations

import warnings
from collections import Counter, OrderedDict
from typing import Any

import torch
from torch import nn

ENABLED = True
"""Whether :class:`DecoderTraces` may trace (module docstring)."""

WARMUP = 16
"""Calls of one signature before it is traced: two samplings of 8 steps."""

MAX_TRACES = 8
"""Traces kept per model, least recently used dropped first."""


class DecoderStack(nn.Module):
    """The decoder layers and the output norm as a function of tensors only (what a trace
    takes): ``h (B, N, L, W)``, the per-layer keys and values, then the masks that are given."""

    def __init__(self, layers: nn.ModuleList, norm: nn.Module, self_mask: bool, cross_mask: bool) -> None:
        super().__init__()
        self.layers, self.norm = layers, norm
        self.self_mask, self.cross_mask = self_mask, cross_mask

    def forward(self, h: torch.Tensor, *args: torch.Tensor) -> torch.Tensor:
        kv, masks = args[: len(self.layers)], list(args[len(self.layers) :])
        self_allowed = masks.pop(0) if self.self_mask else None
        cross_allowed = masks.pop(0) if self.cross_mask else None
        for layer, layer_kv in zip(self.layers, kv, strict=True):
            h = layer(h, self_allowed, layer_kv, cross_allowed)
        out: torch.Tensor = self.norm(h)
        return out


class DecoderTraces:
    """A model's traced decoder stacks by call signature (module docstring)."""

    def __init__(self) -> None:
        self.seen: Counter[tuple[Any, ...]] = Counter()
        self.traces: OrderedDict[tuple[Any, ...], Any] = OrderedDict()

    def __deepcopy__(self, memo: dict[int, Any]) -> DecoderTraces:
        return DecoderTraces()  # a copied model (an EMA copy) traces its own weights

    def __getstate__(self) -> dict[str, Any]:
        return {"seen": Counter(), "traces": OrderedDict()}

    def run(
        self,
        layers: nn.ModuleList,
        norm: nn.Module,
        h: torch.Tensor,
        kv: list[torch.Tensor],
        self_allowed: torch.Tensor | None,
        cross_allowed: torch.Tensor | None,
    ) -> torch.Tensor | None:
        """The traced stack's output for these inputs, or None where the caller runs the eager
        layers (not traceable here, not yet warm, or tracing failed)."""
        if not ENABLED or torch.is_grad_enabled() or layers.training:
            return None
        masks = [m for m in (self_allowed, cross_allowed) if m is not None]
        inputs = (h, *kv, *masks)
        params = [*layers.parameters(), *norm.parameters()]
        # in-place updates only raise versions, so the sum changes with any of them
        weights = (params[0].data_ptr(), sum(p._version for p in params))
        key = (tuple(tuple(t.shape) for t in inputs), self_allowed is not None, h.dtype, h.device, weights)
        if key not in self.traces:
            if len(self.seen) > 1000:  # signatures seen rarely and never traced
                self.seen.clear()
            self.seen[key] += 1
            if self.seen[key] < WARMUP:
                return None
            del self.seen[key]
            self.traces[key] = trace_stack(
                DecoderStack(layers, norm, self_allowed is not None, cross_allowed is not None), inputs
            )
            while len(self.traces) > MAX_TRACES:
                self.traces.popitem(last=False)
        self.traces.move_to_end(key)
        trace = self.traces[key]
        if trace is None:  # tracing failed for this signature
            return None
        out: torch.Tensor = trace(*inputs)
        return out


def trace_stack(stack: DecoderStack, inputs: tuple[torch.Tensor, ...]) -> Any:
    """The frozen trace of ``stack`` for ``inputs``, None where tracing fails."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # deprecation and tracer notes (module docstring)
            traced = torch.jit.trace(stack.eval(), inputs, check_trace=False)  # type: ignore[no-untyped-call]
            return torch.jit.freeze(traced)
    except Exception:  # any tracing failure: the eager layers compute the same
        return None
