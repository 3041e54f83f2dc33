"""Transformer building blocks: pre-norm attention with boolean masks, MLP, and the two layer kinds
(encoder self-attention; decoder self-attention + cross-attention)."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional


class Attention(nn.Module):
    """Multi-head attention; ``allowed`` ``(B, 1 or Lq, Lk)`` bool, True where a query may look,
    or None where every query may look at every key (then no mask is applied, which is cheaper).

    With ``relative_dim`` each (query, key) pair may also carry features ``rel (B, Lq, Lk, F)``
    (where the key lies seen from the query): they add ``W_k rel`` to that pair's key and
    ``W_v rel`` to its value. Both projections start at zero, so the layer first computes plain
    attention. Per head this costs ``q W_k`` once per query (``F`` wide) and one ``Lq x Lk x F``
    contraction each for the logits and the read-out; no ``Lq x Lk x width`` tensor is formed.

    ``fused=False`` computes the attention as two matmuls and a softmax instead of PyTorch's fused
    kernel. For many tiny sequences (the decoder's self-attention: 32 chains of a few pose
    tokens) that is the faster one on a CPU: the fused kernel's per-(batch, head) blocks cost more
    in thread scheduling than they compute (0.71 ms against 0.20 ms for 32 x 4 heads of 6 tokens
    with 2 threads); for one long sequence the fused kernel wins. Both give the same values up to
    rounding, except for a query that may look at no key: zeros from the fused kernel, NaN here
    (the decoder's self-attention never has one: every chain has a real slot).
    """

    def __init__(self, width: int, heads: int, relative_dim: int = 0, fused: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.fused = fused
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.rel_k: nn.Linear | None = None
        self.rel_v: nn.Linear | None = None
        if relative_dim:
            self.rel_k = nn.Linear(relative_dim, width, bias=False)
            self.rel_v = nn.Linear(relative_dim, width, bias=False)
            nn.init.zeros_(self.rel_k.weight)
            nn.init.zeros_(self.rel_v.weight)

    def keys_values(self, memory: torch.Tensor) -> torch.Tensor:
        """``(2, B, heads, Lk, W / heads)``: the projected memory (reusable across queries)."""
        B, Lk, W = memory.shape
        kv: torch.Tensor = self.kv(memory)
        return kv.view(B, Lk, 2, self.heads, W // self.heads).permute(2, 0, 3, 1, 4).contiguous()

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None,
        allowed: torch.Tensor | None,
        kv: torch.Tensor | None = None,
        rel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x (B, Lq, W)`` attends to ``memory (B, Lk, W)`` (or its precomputed ``kv``); ``rel``
        ``(B, Lq, Lk, F)`` the pair features of a layer built with ``relative_dim = F``."""
        B, Lq, W = x.shape
        h = self.heads
        q = self.q(x).view(B, Lq, h, W // h).transpose(1, 2)
        if kv is None:
            assert memory is not None
            kv = self.keys_values(memory)
        d = W // h
        relative = rel is not None and self.rel_k is not None and self.rel_v is not None
        if not relative and self.fused:
            mask = None if allowed is None else allowed[:, None]
            y = functional.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
        elif not relative:  # unfused (class docstring)
            y = masked_softmax(q @ kv[0].transpose(-1, -2) / math.sqrt(d), allowed) @ kv[1]
        else:
            assert rel is not None and self.rel_k is not None and self.rel_v is not None
            F = rel.shape[-1]
            # q . (k + W_k rel) = q . k + (W_k^T q) . rel, per head
            q_rel = torch.einsum("bhqd,hdf->bhqf", q, self.rel_k.weight.view(h, d, F))
            weights = masked_softmax(
                (q @ kv[0].transpose(-1, -2) + torch.einsum("bhqf,bqkf->bhqk", q_rel, rel)) / math.sqrt(d), allowed
            )
            read = torch.einsum("bhqk,bqkf->bhqf", weights, rel)  # the weighted pair features
            y = weights @ kv[1] + torch.einsum("bhqf,hdf->bhqd", read, self.rel_v.weight.view(h, d, F))
        out: torch.Tensor = self.out(y.transpose(1, 2).reshape(B, Lq, W))
        return out


def masked_softmax(logits: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    """Attention weights ``(B, heads, Lq, Lk)`` from ``logits``; no weight where ``allowed (B, 1 or
    Lq, Lk)`` is False (None: every key)."""
    if allowed is not None:
        logits = logits.masked_fill(~allowed[:, None], -math.inf)
    return torch.softmax(logits, dim=-1)


def mlp(width: int, ratio: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, ratio * width), nn.GELU(), nn.Linear(ratio * width, width))


class EncoderLayer(nn.Module):
    """Self-attention among scene tokens, then an MLP (pre-norm, residual)."""

    def __init__(self, width: int, heads: int, ratio: int) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.mlp = mlp(width, ratio)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
        y = self.norm1(x)
        x = x + self.attn(y, y, allowed)
        out: torch.Tensor = x + self.mlp(self.norm2(x))
        return out


class DecoderLayer(nn.Module):
    """Self-attention among the pose tokens of each chain, cross-attention to the scene tokens, MLP
    (pre-norm, residual). The ``N`` chains of a scene share one cross-attention call, their tokens
    flattened into one query sequence, so the scene's keys and values are projected once."""

    def __init__(self, width: int, heads: int, ratio: int, relative_dim: int = 0) -> None:
        super().__init__()
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.self_attn = Attention(width, heads, fused=False)  # tiny sequences (Attention's docstring)
        self.cross_attn = Attention(width, heads, relative_dim)
        self.mlp = mlp(width, ratio)

    def forward(
        self,
        x: torch.Tensor,
        self_allowed: torch.Tensor | None,
        kv: torch.Tensor,
        cross_allowed: torch.Tensor | None,
        rel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x (B, N, L, W)``; ``self_allowed (B, 1, L)``; ``kv`` from :meth:`keys_values` of the
        scene tokens; ``cross_allowed (B, 1 or N * L, T)``; ``rel (B, N * L, T, F)`` or None. A mask
        of None lets every query see every key."""
        B, N, L, W = x.shape
        y = self.norm1(x).flatten(0, 1)
        allowed = None if self_allowed is None else self_allowed[:, None].expand(B, N, 1, L).flatten(0, 1)
        x = x + self.self_attn(y, y, allowed).view(B, N, L, W)
        x = x + self.cross_attn(self.norm2(x).view(B, N * L, W), None, cross_allowed, kv, rel).view(B, N, L, W)
        out: torch.Tensor = x + self.mlp(self.norm3(x))
        return out

    def keys_values(self, memory: torch.Tensor) -> torch.Tensor:
        return self.cross_attn.keys_values(memory)
