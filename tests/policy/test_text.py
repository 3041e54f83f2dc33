"""The frozen sentence model (real, offline) behind TextCache."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from comok.errors import InvalidInputError
from comok.policy.config import TEXT_DIM
from comok.policy.text import TextCache


def test_real_embeddings_are_cached_normalised_and_meaningful(tmp_path: Path) -> None:
    cache = TextCache()
    e = cache.embed(["hang the mug on the rack", "put the cup on the hook", "pour water into the container"])
    assert e.shape == (3, TEXT_DIM) and torch.allclose(e.norm(dim=-1), torch.ones(3), atol=1e-5)
    # a paraphrase is nearer than another task
    assert float(e[0] @ e[1]) > float(e[0] @ e[2]) + 0.1
    before = len(cache.table)
    again = cache.embed(["hang the mug on the rack", ""])
    assert len(cache.table) == before and torch.equal(again[0], e[0]) and torch.count_nonzero(again[1]) == 0
    cache.save(tmp_path / "texts.safetensors")
    loaded = TextCache.load(tmp_path / "texts.safetensors")
    assert torch.equal(loaded.embed(["put the cup on the hook"])[0], e[1]) and not loaded.missing(cache.table)
    with pytest.raises(InvalidInputError, match="sentence"):
        cache.add(["   "])
