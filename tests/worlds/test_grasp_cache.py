"""The on-disk cache of per-object grasp sets (:mod:`comok.worlds.tasks.cache`).

One real grasp set is verified (tripod heldout 0, a few seconds); the other tests replace the
physics by a stub that counts its calls.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comok.data import DatasetStore, generate
from comok.data.generate import GRASP_CACHE
from comok.data.schema import SceneSample
from comok.worlds.tasks import antipodal, cache, grasping
from comok.worlds.tasks.antipodal import VerifiedGrasps, verified_grasps
from comok.worlds.tasks.base import CheckResult
from comok.worlds.tasks.grasping import verified_mug_grasps
from tests.data import synthetic_producer

RESULTS = (
    CheckResult(True, "held through lift and shake (slip 1.2 mm)", {"slip_m": 0.0012, "lift_height_m": 0.1499999}),
    CheckResult(False, "no finger opening fits around the object at this grasp"),
    CheckResult(False, "", {"x": -0.0, "y": 1e-300, "ü": 3.0}),
)


def fake_verified(*_: object) -> VerifiedGrasps:
    rng = np.random.default_rng(0)
    return VerifiedGrasps(rng.normal(size=(2, 4, 4)), np.array([0.03, 0.05]), rng.normal(size=(3, 4, 4)), RESULTS, 7)


class Counter:
    """A stand-in compute function that counts its calls."""

    def __init__(self, fn: object) -> None:
        self.fn, self.calls = fn, 0

    def __call__(self, *args: object) -> object:
        self.calls += 1
        return self.fn(*args)  # type: ignore[operator]


def must_not_run(*_: object) -> VerifiedGrasps:
    raise AssertionError("recomputed although the disk cache holds the entry")


@pytest.fixture(autouse=True)
def cold_caches(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.delenv(cache.ENV, raising=False)
    verified_grasps.cache_clear()
    verified_mug_grasps.cache_clear()
    yield
    verified_grasps.cache_clear()  # stubbed results must not reach other tests
    verified_mug_grasps.cache_clear()


def assert_same(a: VerifiedGrasps, b: VerifiedGrasps) -> None:
    for key in ("T_obj_tcp", "width", "tested"):
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype == np.float64 and x.shape == y.shape
        np.testing.assert_array_equal(x, y, strict=True)
        assert not y.flags.writeable
    assert a.results == b.results and a.num_candidates == b.num_candidates
    assert [type(v) for r in b.results for v in r.figures.values()] == [float] * sum(len(r.figures) for r in b.results)


def test_disk_round_trip_of_a_real_grasp_set_is_exact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    fresh = verified_grasps("tripod", "heldout", 0)  # computed now, written to disk
    assert len(fresh) > 0 and len(fresh.results) > 0
    files, path = list(tmp_path.iterdir()), cache.entry_path("verified_grasps", ("tripod", "heldout", 0), tmp_path)
    assert path is not None and files == [path]
    assert files[0].name.startswith("verified_grasps-tripod-heldout-0-") and cache.CACHE_VERSION in files[0].name
    verified_grasps.cache_clear()
    monkeypatch.setattr(antipodal, "verify_asset", must_not_run)
    loaded = verified_grasps("tripod", "heldout", 0)  # read from the file
    assert loaded is not fresh
    assert_same(fresh, loaded)
    assert verified_grasps("tripod", "heldout", 0) is loaded  # the per-process cache is still in front


def test_second_cold_call_reads_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    compute = Counter(fake_verified)
    monkeypatch.setattr(antipodal, "verify_asset", compute)
    first = verified_grasps("box", "train", 1)
    verified_grasps.cache_clear()
    second = verified_grasps(family="box", split="train", index=1)  # keywords: the same entry
    assert compute.calls == 1
    assert_same(first, second)
    verified_grasps("box", "train", 2)  # other arguments: another entry
    assert compute.calls == 2 and len(list(tmp_path.glob("*.npz"))) == 2


def test_mug_grasps_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    poses = np.random.default_rng(1).normal(size=(1, 4, 4))
    compute = Counter(lambda *_: (poses, RESULTS))
    monkeypatch.setattr(grasping, "check_mug_grasps", compute)
    verified_mug_grasps("heldout", 3)
    verified_mug_grasps.cache_clear()
    loaded, results = verified_mug_grasps("heldout", 3)
    assert compute.calls == 1 and results == RESULTS
    assert loaded.dtype == np.float64
    np.testing.assert_array_equal(loaded, poses, strict=True)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong arrays"])
def test_a_corrupt_entry_is_recomputed_and_overwritten(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str
) -> None:
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    compute = Counter(fake_verified)
    monkeypatch.setattr(antipodal, "verify_asset", compute)
    good = verified_grasps("box", "train", 1)
    path = cache.entry_path("verified_grasps", ("box", "train", 1))
    assert path is not None and path.is_file()
    if damage == "garbage":
        path.write_bytes(b"not an npz file")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    else:
        key = cache.entry_key("verified_grasps", ("box", "train", 1))
        cache.write_entry(path, key, {"T_obj_tcp": np.zeros(3)})
    verified_grasps.cache_clear()
    with pytest.warns(cache.CacheWarning, match="recomputing"):
        again = verified_grasps("box", "train", 1)
    assert compute.calls == 2
    assert_same(good, again)
    arrays = cache.read_entry(path, cache.entry_key("verified_grasps", ("box", "train", 1)))
    assert arrays is not None  # overwritten with a good entry
    assert_same(good, antipodal.decode_verified(arrays))


def test_a_new_version_does_not_reuse_old_entries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    compute = Counter(fake_verified)
    monkeypatch.setattr(antipodal, "verify_asset", compute)
    verified_grasps("box", "train", 1)
    cache.version.cache_clear()
    monkeypatch.setattr(cache, "CACHE_VERSION", "c-test")
    try:
        verified_grasps.cache_clear()
        verified_grasps("box", "train", 1)
        assert compute.calls == 2 and len(list(tmp_path.glob("*.npz"))) == 2
    finally:
        cache.version.cache_clear()


def test_no_cache_folder_means_no_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    compute = Counter(fake_verified)
    monkeypatch.setattr(antipodal, "verify_asset", compute)
    assert cache.cache_dir() is None and cache.entry_path("verified_grasps", ("box", "train", 1)) is None
    verified_grasps("box", "train", 1)
    verified_grasps.cache_clear()
    verified_grasps("box", "train", 1)
    assert compute.calls == 2
    assert not list(tmp_path.rglob("*"))


def test_set_cache_dir_sets_the_environment(tmp_path: Path) -> None:
    with cache.using_cache_dir(tmp_path / "a") as root:
        assert root == tmp_path / "a" and os.environ[cache.ENV] == str(tmp_path / "a")
        cache.set_cache_dir(None)
        assert cache.cache_dir() is None
    assert cache.ENV not in os.environ
    cache.set_cache_dir(tmp_path)
    try:
        assert cache.cache_dir() == tmp_path
    finally:
        cache.set_cache_dir(None)


seen_dirs: list[str | None] = []


def env_producer(task: str, split: str, seed: int) -> SceneSample:
    """A physics-free producer that records the cache folder it runs with."""
    seen_dirs.append(os.environ.get(cache.ENV))
    return synthetic_producer(task, split, seed)


def test_generate_caches_into_the_dataset_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "ds"
    settings: dict[str, Any] = dict(num=2, out=out, num_points=64, shard_size=1, progress=False,
                    producer=f"{__name__}:env_producer")  # fmt: skip
    seen_dirs.clear()
    generate("mug_on_rack", "train", **settings)
    assert seen_dirs == [str(out.absolute() / GRASP_CACHE)] * 2 and cache.ENV not in os.environ
    entry = out / GRASP_CACHE / "verified_grasps-x.npz"  # a cache entry does not disturb the store or resume
    cache.write_entry(entry, "x", {"a": np.zeros(2)})
    store = DatasetStore(out)
    store.verify()
    assert len(store) == 2 and store.missing() == {}
    summary = generate("mug_on_rack", "train", **(settings | {"num": 3}))
    assert summary.samples_computed == 1 and len(DatasetStore(out)) == 3
    monkeypatch.setenv(cache.ENV, str(tmp_path / "mine"))  # an explicit folder wins
    seen_dirs.clear()
    generate("mug_on_rack", "train", **(settings | {"num": 4}))
    assert seen_dirs == [str(tmp_path / "mine")]
