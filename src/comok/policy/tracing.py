"""The pose network run as a traced, frozen TorchScript graph where a sampler calls it often.

A reverse step of the sampler is a few hundred small tensor operations (192 pose tokens of 128
numbers at 32 candidates), and on a CPU a good part of the network's time goes to Python calling
them one by one rather than to the operations themselves. A traced graph (:func:`torch.jit.trace`,
then :func:`torch.jit.freeze`) of :meth:`~comok.policy.model.ComokPolicy.pose_network` (the input
projections, the decoder layers, the output norm) and, for a reverse step, of ``read_out`` (the
clean-pose estimate) runs the same operations on the same kernels from C++, so its outputs are
bitwise those of the eager code; on the 2-core machine of ``benchmarks/bench_policy.py`` a reverse
step takes about 1 ms (an eighth) less. The look-ups in the cloud (the pose patches' k-d tree, the
moved objects) stay eager, before the graph.

When: only where nothing is differentiated (``torch.no_grad`` or inference mode) and the model is
in eval mode, without ``relative_attention`` (whose pair features the graph does not take); every
other call runs eagerly. A trace is made for a call signature (the inputs' shapes and which are
given, dtype, device, the weights' versions) once it has been seen :data:`WARMUP` times, so a
one-off prediction never pays for tracing (about a third of a second for the default model) and a
loop of samplings pays once per chain layout; at most :data:`MAX_TRACES` are kept. Changing the
weights in place (an optimizer step, ``load_state_dict``) bumps their versions, so a stale trace is
never used. ``ENABLED = False`` turns tracing off.

TorchScript is deprecated in favour of ``torch.compile``, whose CPU backend needs a C++ compiler
at run time and tens of seconds per shape, and gave less here (a compiled decoder: 79 against 86
ms a sampling); the pinned torch still traces, the deprecation warnings are silenced for the
trace, and where tracing fails the eager code runs.
"""

from __future__ import annotations

import warnings
from collections import Counter, OrderedDict
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

if TYPE_CHECKING:
    from comok.policy.model import ComokPolicy

ENABLED = True
"""Whether :class:`NetworkTraces` may trace (module docstring)."""

WARMUP = 16
"""Calls of one signature before it is traced: two samplings of 8 steps."""

MAX_TRACES = 8
"""Traces kept per model, least recently used dropped first."""


class PoseNetwork(nn.Module):
    """A model's :meth:`~comok.policy.model.ComokPolicy.pose_network` as a function of the
    tensors it is given (what a trace takes), the absent optional inputs fixed as None."""

    def __init__(self, model: ComokPolicy, present: tuple[bool, ...], read_out: bool) -> None:
        super().__init__()
        self.model, self.present, self.read_out = model, present, read_out

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        given = iter(tensors)
        args = [next(given) if here else None for here in self.present]
        h = self.model.pose_network(*args)  # type: ignore[arg-type]
        if not self.read_out:
            return (h,)
        T, s = tensors[0], tensors[1]
        return (h, *self.model.read_out(T, s, h))


class NetworkTraces:
    """A model's traced pose networks by call signature (module docstring)."""

    def __init__(self) -> None:
        self.seen: Counter[tuple[Any, ...]] = Counter()
        self.traces: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
        # the model's parameters, listed once: a parameter replaced by a new object (which no
        # comok code does; loading and optimizer steps write in place) would go unseen
        self.params: list[torch.Tensor] | None = None

    def __deepcopy__(self, memo: dict[int, Any]) -> NetworkTraces:
        return NetworkTraces()  # a copied model (an EMA copy) traces its own weights

    def __getstate__(self) -> dict[str, Any]:
        return {"seen": Counter(), "traces": OrderedDict(), "params": None}

    def run(
        self, model: ComokPolicy, args: tuple[torch.Tensor | None, ...], read_out: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None] | None:
        """``model.pose_network(*args)`` (and, with ``read_out``, ``model.read_out`` of it) by its
        trace, or None where the caller runs it eagerly (not traceable here, not yet warm, or
        tracing failed)."""
        if not ENABLED or torch.is_grad_enabled() or model.training:
            return None
        present = tuple(a is not None for a in args)
        inputs = tuple(a for a in args if a is not None)
        if self.params is None:  # walking the module tree costs 0.2 ms, the versions 0.01 ms
            self.params = list(model.parameters())
        # in-place updates only raise versions, so the sum changes with any of them; new storage
        # (a move to another device) changes an address
        weights = (sum(p.data_ptr() for p in self.params), sum(p._version for p in self.params))
        key = (tuple(tuple(t.shape) for t in inputs), present, read_out, inputs[0].dtype, inputs[0].device, weights)
        if key not in self.traces:
            if len(self.seen) > 1000:  # signatures seen rarely and never traced
                self.seen.clear()
            self.seen[key] += 1
            if self.seen[key] < WARMUP:
                return None
            del self.seen[key]
            self.traces[key] = trace_network(PoseNetwork(model, present, read_out), inputs)
            while len(self.traces) > MAX_TRACES:
                self.traces.popitem(last=False)
        self.traces.move_to_end(key)
        trace = self.traces[key]
        if trace is None:  # tracing failed for this signature
            return None
        out = trace(*inputs)
        return (out[0], out[1], out[2]) if read_out else (out[0], None, None)


def trace_network(network: PoseNetwork, inputs: tuple[torch.Tensor, ...]) -> Any:
    """The frozen trace of ``network`` for ``inputs``, None where tracing fails."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # deprecation and tracer notes (module docstring)
            traced = torch.jit.trace(network.eval(), inputs, check_trace=False)  # type: ignore[no-untyped-call]
            return torch.jit.freeze(traced)
    except Exception:  # any tracing failure: the eager layers compute the same
        return None
