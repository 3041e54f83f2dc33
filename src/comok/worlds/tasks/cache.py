"""On-disk cache of expensive per-object-instance results (e.g. physics-checked grasp sets).

Results computed once per object instance in the object frame (see
:func:`~comok.worlds.tasks.antipodal.verified_grasps`) are kept as ``.npz`` files in the folder
named by the environment variable :data:`ENV` (``COMOK_CACHE_DIR``); unset or empty, nothing is
read or written. :func:`set_cache_dir` / :func:`using_cache_dir` set the variable, so worker
processes started afterwards (fork or spawn) use the same folder.

An entry is ``<dir>/<function>-<arg>-...-<version>.npz`` (characters other than letters, digits,
``.``, ``_`` and ``+`` become ``_``) holding numpy arrays only, read with ``allow_pickle=False``,
plus the full key as the string array ``__key__``, checked on reading. The version is
:func:`version`: :data:`CACHE_VERSION`, :data:`comok.data.schema.GENERATOR_VERSION` and the MuJoCo
version, so changing how results are computed (bump :data:`CACHE_VERSION`), what a seed produces
or the simulator never reuses an old entry. Writes are atomic (:func:`comok.fileio.atomic_write_bytes`):
concurrent processes see a complete entry or none, and two writing the same entry write the same
bytes. An entry that cannot be read or decoded is recomputed and overwritten with a warning; a
failed write only warns. Delete the folder (or any file in it) to clear the cache.
"""

from __future__ import annotations

import functools
import inspect
import io
import os
import re
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np
from numpy.typing import NDArray

from comok.fileio import atomic_write_bytes
from comok.worlds.tasks.base import CheckResult

ENV = "COMOK_CACHE_DIR"
CACHE_VERSION = "c1"
"""Bump when a cached function computes something different for the same arguments."""
KEY = "__key__"

P = ParamSpec("P")
R = TypeVar("R")
Arrays = Mapping[str, NDArray[Any]]


class CacheWarning(UserWarning):
    """A cache entry could not be read (it is recomputed) or written (the result is still returned)."""


def cache_dir() -> Path | None:
    """The cache folder from ``$COMOK_CACHE_DIR``, or None when it is unset or empty."""
    value = os.environ.get(ENV, "")
    return Path(value) if value else None


def set_cache_dir(path: str | os.PathLike[str] | None) -> None:
    """Set ``$COMOK_CACHE_DIR`` to ``path`` (None: unset it, no disk cache) for this process and the
    processes it starts from now on."""
    if path is None:
        os.environ.pop(ENV, None)
    else:
        os.environ[ENV] = os.fspath(path)


@contextmanager
def using_cache_dir(path: str | os.PathLike[str] | None) -> Iterator[Path | None]:
    """Within the block the cache folder is ``path`` (None: no disk cache); restored on exit."""
    old = os.environ.get(ENV)
    set_cache_dir(path)
    try:
        yield cache_dir()
    finally:
        set_cache_dir(old)


@functools.cache
def version() -> str:
    """The version part of every key: cache format, generator and simulator versions."""
    from comok.data.schema import GENERATOR_VERSION  # here, not at import: comok.data imports the worlds

    try:
        import mujoco

        sim = f"mujoco{mujoco.__version__}"
    except ImportError:  # pragma: no cover - the worlds need mujoco
        sim = "nomujoco"
    return f"{CACHE_VERSION}+{GENERATOR_VERSION}+{sim}"


def entry_key(name: str, args: tuple[object, ...]) -> str:
    """The full key of ``name(*args)``: the function name, each argument's repr, the version."""
    return "|".join([name, *(repr(a) for a in args), version()])


def entry_path(name: str, args: tuple[object, ...], root: Path | None = None) -> Path | None:
    """Where the entry of ``name(*args)`` lives, or None without a cache folder."""
    root = cache_dir() if root is None else root
    if root is None:
        return None
    parts = [name, *(str(a) for a in args), version()]
    return root / ("-".join(re.sub(r"[^A-Za-z0-9._+]", "_", p) for p in parts) + ".npz")


def read_entry(path: Path, key: str) -> dict[str, NDArray[Any]] | None:
    """The arrays stored at ``path`` under ``key``; None when there is no file or it holds another key.
    Raises when the file cannot be read (a damaged entry)."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    if str(arrays.pop(KEY, "")) != key:
        return None
    return arrays


def write_entry(path: Path, key: str, arrays: Arrays) -> None:
    """Store ``arrays`` (names must not start with ``__``) at ``path`` atomically."""
    buf = io.BytesIO()
    payload: dict[str, Any] = {KEY: np.array(key), **arrays}
    np.savez(buf, **payload)
    atomic_write_bytes(path, buf.getvalue())


def encode_results(results: tuple[CheckResult, ...], prefix: str = "results") -> dict[str, NDArray[Any]]:
    """:class:`CheckResult` s as arrays: ``<prefix>_success`` bool ``(m,)``, ``_reason`` str ``(m,)``,
    ``_num_figures`` int64 ``(m,)`` and the figures of all results in order, ``_figure_name`` str and
    ``_figure_value`` float64 ``(F,)``. Exact for what the checks produce (float figures; reasons
    that do not end in NUL characters, which numpy strings drop)."""
    names = [k for r in results for k in r.figures]
    values = [float(v) for r in results for v in r.figures.values()]
    return {
        f"{prefix}_success": np.array([r.success for r in results], dtype=bool),
        f"{prefix}_reason": np.array([r.reason for r in results], dtype=np.str_),
        f"{prefix}_num_figures": np.array([len(r.figures) for r in results], dtype=np.int64),
        f"{prefix}_figure_name": np.array(names, dtype=np.str_),
        f"{prefix}_figure_value": np.array(values, dtype=np.float64),
    }


def decode_results(arrays: Arrays, prefix: str = "results") -> tuple[CheckResult, ...]:
    """The inverse of :func:`encode_results`."""
    success, reason = arrays[f"{prefix}_success"], arrays[f"{prefix}_reason"]
    counts = arrays[f"{prefix}_num_figures"]
    names, values = arrays[f"{prefix}_figure_name"], arrays[f"{prefix}_figure_value"]
    if not len(success) == len(reason) == len(counts) or int(counts.sum()) != len(names) or len(names) != len(values):
        raise ValueError(f"inconsistent {prefix} arrays")
    ends = np.cumsum(counts)
    out = []
    for i in range(len(success)):
        lo, hi = int(ends[i] - counts[i]), int(ends[i])
        figures = {str(names[j]): float(values[j]) for j in range(lo, hi)}
        out.append(CheckResult(bool(success[i]), str(reason[i]), figures))
    return tuple(out)


def disk_cached(
    encode: Callable[[R], Arrays], decode: Callable[[Arrays], R], name: str | None = None
) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorator: cache the results of a function of str / int / float / bool arguments on disk.

    ``encode`` turns a result into numpy arrays (no object arrays) and ``decode`` is its exact
    inverse. The entry name is ``name`` (default: the function's ``__name__``) and the bound
    arguments (defaults filled in). Without a cache folder, or with other argument types, the
    function is simply called. The undecorated function is ``__wrapped__``.
    """

    def decorator(fn: Callable[P, R]) -> Callable[P, R]:
        signature = inspect.signature(fn)
        label = fn.__name__ if name is None else name

        @functools.wraps(fn)
        def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
            root = cache_dir()
            if root is None:
                return fn(*args, **kwargs)
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            values = tuple(v.item() if isinstance(v, np.generic) else v for v in bound.arguments.values())
            if not all(isinstance(v, str | int | float | bool) for v in values):
                return fn(*args, **kwargs)
            key, path = entry_key(label, values), entry_path(label, values, root)
            assert path is not None
            try:
                arrays = read_entry(path, key)
                if arrays is not None:
                    return decode(arrays)
            except Exception as err:  # a damaged, truncated or foreign file: compute it again
                warnings.warn(
                    f"unreadable cache entry {path} ({type(err).__name__}: {err}); recomputing it",
                    CacheWarning,
                    stacklevel=2,
                )
            result = fn(*args, **kwargs)
            try:
                write_entry(path, key, encode(result))
            except OSError as err:
                warnings.warn(
                    f"could not write cache entry {path} ({err}); continuing without it", CacheWarning, stacklevel=2
                )
            return result

        return wrapper

    return decorator
