"""Checkpoints: safetensors weights + the resolved config as JSON (+ training state to resume).

A model folder (what prediction loads, and what ships in ``src/comok/policy/default/``)::

    config.json              {"format": "comok.policy/1", "policy": {...}, "train": {...}, "step": n, ...}
    model.safetensors        EMA weights of :class:`~comok.policy.model.ComokPolicy`
    text_cache.safetensors   embeddings of every task / sub-task text seen in training

A training checkpoint (``RUN/checkpoints/step_XXXXXXX/``) adds ``train_model.safetensors`` (the raw
weights) and ``state.pt`` (optimizer, LR schedule, EMA bookkeeping and step; tensors and plain
values only, read back with ``torch.load(weights_only=True)``). Every file is written atomically and
the folder is renamed into place last, so an interrupted save leaves the previous checkpoint.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from comok.errors import ComokError
from comok.fileio import atomic_write_bytes, atomic_write_text
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy
from comok.policy.ranker import Ranker, load_ranker
from comok.policy.text import TextCache

FORMAT = "comok.policy/1"
CONFIG, WEIGHTS, TEXTS, RAW_WEIGHTS, STATE = (
    "config.json",
    "model.safetensors",
    "text_cache.safetensors",
    "train_model.safetensors",
    "state.pt",
)


class CheckpointError(ComokError):
    """A checkpoint folder is missing, incomplete or corrupt; the message names the file."""


@dataclass
class LoadedPolicy:
    """A model ready to predict: the network (EMA weights, eval mode), its text cache and config JSON."""

    model: ComokPolicy
    texts: TextCache
    config: dict[str, Any]
    path: Path
    ranker: Ranker | None = None  # the folder's ranking head (comok.policy.ranker), if it has one


def state_dict_bytes(module: torch.nn.Module) -> bytes:
    return save_safetensors({k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()})


def save_model_folder(
    folder: Path,
    ema_model: torch.nn.Module,
    texts: TextCache,
    config: dict[str, Any],
    extra: dict[str, bytes] | None = None,
    fmt: str = FORMAT,
) -> None:
    """Write a model folder atomically: files into ``folder.tmp``, then rename over ``folder``.
    ``fmt`` is the folder's format tag (``comok.policy/1``, ``comok.grounding/1``)."""
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    atomic_write_bytes(tmp / WEIGHTS, state_dict_bytes(ema_model))
    texts.save(tmp / TEXTS)
    for name, data in (extra or {}).items():
        atomic_write_bytes(tmp / name, data)
    atomic_write_text(tmp / CONFIG, json.dumps({"format": fmt, **config}, indent=2, sort_keys=True) + "\n")
    old = folder.with_name(folder.name + ".old")
    if folder.exists():
        os.replace(folder, old)
    os.replace(tmp, folder)
    if old.exists():
        shutil.rmtree(old)


def read_config(folder: Path, fmt: str = FORMAT) -> dict[str, Any]:
    path = folder / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; a model folder holds {CONFIG}, {WEIGHTS} and {TEXTS}")
    try:
        data = json.loads(path.read_text("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != fmt:
        found = data.get("format") if isinstance(data, dict) else None
        raise CheckpointError(f"{path}: format {found!r}, expected {fmt!r}")
    return data


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        return load_safetensors(path.read_bytes())
    except (SafetensorError, ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: corrupt safetensors file ({exc})") from exc


def load_weights(module: torch.nn.Module, path: Path) -> None:
    """Load ``path`` into ``module`` strictly; a mismatch names the file and the keys."""
    weights = read_weights(path)
    missing, unexpected = module.state_dict().keys() - weights.keys(), weights.keys() - module.state_dict().keys()
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: does not match the config's network (missing {sorted(missing)[:5]}, "
            f"unexpected {sorted(unexpected)[:5]})"
        )
    try:
        module.load_state_dict(weights)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: tensor shapes do not match the config ({exc})") from exc


def load_policy(folder: str | os.PathLike[str], ranker: bool = True) -> LoadedPolicy:
    """Load a model folder, a training checkpoint, or a run folder (its ``model/``); ``ranker``:
    also its ranking heads (:mod:`comok.policy.ranker`), if it has them."""
    path = Path(folder)
    if (path / "model" / CONFIG).is_file():  # a run folder: its latest EMA model
        path = path / "model"
    config = read_config(path)
    try:
        policy_cfg = PolicyConfig.from_dict(config.get("policy", {}))
    except ComokError as exc:
        raise CheckpointError(f"{path / CONFIG}: {exc}") from exc
    model = ComokPolicy(policy_cfg)
    load_weights(model, path / WEIGHTS)
    model.eval()
    try:
        texts = TextCache.load(path / TEXTS)
    except (SafetensorError, OSError, ComokError) as exc:
        raise CheckpointError(f"{path / TEXTS}: unreadable ({exc})") from exc
    return LoadedPolicy(model, texts, config, path, load_ranker(path, model) if ranker else None)


DEFAULT_MODEL = Path(__file__).parent / "default"
"""The shipped model folder (trained by the commands in its ``README.md``)."""


def load_default_policy() -> LoadedPolicy:
    """The shipped default model."""
    if not (DEFAULT_MODEL / CONFIG).is_file():
        raise CheckpointError(
            f"{DEFAULT_MODEL}: the shipped model is missing; reinstall comok, or pass a trained run folder"
        )
    return load_policy(DEFAULT_MODEL)


def state_bytes(state: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def read_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing (not a training checkpoint)")
    try:
        state: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for bad files
        raise CheckpointError(f"{path}: corrupt training state ({type(exc).__name__}: {exc})") from exc
    return state
