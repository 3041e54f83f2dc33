"""The loader: padding and masks, normalisation back to metres, augmentation that keeps labels on
the points, one chain per step, task mixing, and the documented batch table."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from comok.data import schema as keys
from comok.data.loader import NO_AUGMENT, AugmentConfig, ComokDataset, LoaderConfig, batch_to_metres, make_loader
from comok.data.schema import BATCH_TABLE
from comok.data.store import SHARDS, CorruptShardError, DatasetStore, register_stream, write_shard
from comok.errors import InvalidInputError
from tests.data import synthetic_record

ROOT = Path(__file__).resolve().parents[2]
SHAPES = ((1,), (2,), (3,), (2, 1), (1, 3), (3, 2, 1), (2, 2, 2), (1, 1, 3))
"""Stage structures of the single-chain samples: K of each stage (1 to 3 stages, K 1 to 3)."""


def write(root: Path, records: list, stream: str = "mug_on_rack-train") -> None:  # type: ignore[type-arg]
    store = DatasetStore.create(root, records[0].num_points, 4)
    task, split = records[0].task, records[0].split
    register_stream(store, stream, {"task": task, "split": split, "seed": 0, "num": len(records)})
    for start in range(0, len(records), 4):
        store.add_shard(write_shard(root, stream, start, records[start : start + 4]))


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("single") / "ds"
    write(root, [synthetic_record(i, (shape,), rgb=i % 2 == 0) for i, shape in enumerate(SHAPES)])
    return root


def test_masks_and_padding_for_1_to_3_stages_and_k_1_to_3(single: Path) -> None:
    ds = ComokDataset(single, LoaderConfig(augment=None, normalize=False))
    assert len(ds) == len(SHAPES)
    for i, shape in enumerate(SHAPES):
        item, record = ds[i], ds.record(i)
        chain = record.chains[0]
        n = len(shape)
        assert item[keys.STAGE_MASK].tolist() == [s < n for s in range(3)]
        assert item[keys.NUM_FRAMES].tolist() == [*shape, *(0,) * (3 - n)]
        assert item[keys.FRAME_MASK].tolist() == [[s < n and k < shape[s] for k in range(3)] for s in range(3)]
        assert item[keys.IS_GRIPPER].tolist() == [s == 0 for s in range(3)] if n else True
        for s in range(3):
            if s < n:
                stage = chain.stages[s]
                k = shape[s]
                assert np.allclose(item[keys.T_ACTION_SEQ][s, :k], stage.T_action_seq, atol=1e-6)
                assert np.allclose(item[keys.T_ACTION_SEQ][s, k:], np.eye(4))
                want = record.instance == record.names.index("mug") if s else np.zeros(len(record.instance), bool)
                assert np.array_equal(item[keys.MANIPULATED_MASK][s], want)
                env = record.names.index(record.stage_env[s])
                assert np.array_equal(item[keys.ENV_MASK][s], record.instance == env)
                assert item[keys.STAGE_TEXTS][s] == stage.task
            else:
                assert np.allclose(item[keys.T_ACTION_SEQ][s], np.eye(4)) and np.allclose(
                    item[keys.T_AFFORDANCE][s], np.eye(4)
                )
                assert not item[keys.MANIPULATED_MASK][s].any() and item[keys.STAGE_TEXTS][s] == ""
        assert bool(item[keys.HAS_RGB]) == (i % 2 == 0)
    with pytest.raises(InvalidInputError, match="s_max"):
        ComokDataset(single, LoaderConfig(s_max=2))[5]


def test_batch_matches_the_table_and_the_docs(single: Path) -> None:
    loader = make_loader(single, LoaderConfig(), batch_size=4)
    batch = next(iter(loader))
    assert set(batch) == {row[0] for row in BATCH_TABLE}
    sizes = {"B": 4, "P": 256, "S": 3, "K": 3}
    for key, shape, dtype, _ in BATCH_TABLE:
        value = batch[key]
        if dtype == "str":
            assert isinstance(value, list) and len(value) == 4
            continue
        want = tuple(int(sizes.get(d, d)) for d in re.findall(r"\w+", shape))
        assert tuple(value.shape) == want, key
        assert value.dtype == getattr(torch, dtype), key
    docs = (ROOT / "docs" / "data.md").read_text()
    for key, shape, _, _ in BATCH_TABLE:
        assert re.search(rf"^\| `{key}` \| `{re.escape(shape)}`", docs, re.M), f"{key} is not in docs/data.md"


def test_normalisation_round_trips_to_metres(single: Path) -> None:
    ds = ComokDataset(single, LoaderConfig(augment=None))
    batch = next(iter(make_loader(single, LoaderConfig(augment=None), batch_size=8)))
    for b in range(8):
        i = int(batch[keys.INDEX][b])
        record = ds.record(i)
        centre, scale = batch[keys.CENTRE][b].double(), batch[keys.SCALE][b].double()
        points = batch[keys.POINTS][b].double() * scale + centre
        assert np.allclose(points.numpy(), record.points, atol=1e-6)
        assert float(batch[keys.POINTS][b].norm(dim=1).max()) == pytest.approx(1.0, abs=1e-5)
        metres = batch_to_metres(batch[keys.T_ACTION_SEQ].double(), batch)[b]
        chain = record.chains[int(batch[keys.CHAIN_INDEX][b])]
        for s, stage in enumerate(chain.stages):
            assert np.allclose(metres[s, : stage.num_frames].numpy(), stage.T_action_seq, atol=2e-6)
        aff = batch_to_metres(batch[keys.T_AFFORDANCE].double(), batch)[b]
        assert np.allclose(aff[: len(chain)].numpy(), [s.T_affordance for s in chain.stages], atol=2e-6)
    fixed = ComokDataset(single, LoaderConfig(augment=None, scale=1.0))[0]
    assert fixed[keys.SCALE] == 1.0


def nearest(points: np.ndarray, x: np.ndarray) -> float:
    return float(np.linalg.norm(points - x, axis=1).min())


@pytest.mark.parametrize("object_only", [False, True])
def test_augmentation_moves_labels_with_the_points(tmp_path: Path, object_only: bool) -> None:
    root = tmp_path / "ds"
    write(root, [synthetic_record(i, ((2, 3),), object_only=object_only) for i in range(2)])
    aug = AugmentConfig(translation_jitter=0.05, dropout=0.0, noise_std=0.0)
    ds = ComokDataset(root, LoaderConfig(augment=aug))
    record = ds.record(0)
    vertical = []
    for epoch in range(6):
        ds.set_epoch(epoch)
        batch = next(iter(torch.utils.data.DataLoader([ds[0]], batch_size=1, collate_fn=_collate)))
        T_aug = batch[keys.T_AUG][0].double().numpy()
        vertical.append(abs(T_aug[2, 2]))
        points = batch[keys.POINTS][0].double() * batch[keys.SCALE][0].double() + batch[keys.CENTRE][0].double()
        assert np.allclose(points.numpy(), record.points @ T_aug[:3, :3].T + T_aug[:3, 3], atol=1e-5)
        aff = batch_to_metres(batch[keys.T_AFFORDANCE].double(), batch)[0, 1].numpy()
        stored = record.chains[0].stages[1].T_affordance
        assert np.allclose(aff, T_aug @ stored, atol=1e-5)  # the label moved with the scene
        assert nearest(points.numpy(), aff[:3, 3]) == pytest.approx(nearest(record.points, stored[:3, 3]), abs=1e-5)
        seq = batch_to_metres(batch[keys.T_ACTION_SEQ].double(), batch)[0, 0, :2].numpy()
        assert np.allclose(np.linalg.inv(T_aug) @ seq, record.chains[0].stages[0].T_action_seq, atol=1e-5)
    if object_only:
        assert min(vertical) < 0.99  # full SO(3): z is tipped over
    else:
        assert np.allclose(vertical, 1.0)  # rotation about z only: table stays horizontal


def _collate(samples: list) -> dict:  # type: ignore[type-arg]
    from comok.data.loader import collate

    return collate(samples)


def test_dropout_and_noise_keep_the_point_count(single: Path) -> None:
    ds = ComokDataset(single, LoaderConfig(augment=AugmentConfig(dropout=0.5, noise_std=0.01)))
    item = ds[0]
    assert item[keys.POINTS].shape == (256, 3) and item[keys.INSTANCE].shape == (256,)
    plain = ComokDataset(single, LoaderConfig(augment=NO_AUGMENT))[0]
    assert not np.allclose(item[keys.POINTS], plain[keys.POINTS])


def test_one_chain_per_step_covers_the_label_set(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write(root, [synthetic_record(0, ((2, 3),) * 5)])
    ds = ComokDataset(root, LoaderConfig(augment=None, normalize=False))
    record = ds.record(0)
    seen = set()
    for epoch in range(40):
        ds.set_epoch(epoch)
        item = ds[0]
        c = int(item[keys.CHAIN_INDEX])
        seen.add(c)
        assert int(item[keys.NUM_CHAINS]) == 5
        assert np.allclose(item[keys.T_ACTION_SEQ][1], record.chains[c].stages[1].T_action_seq, atol=1e-6)
    assert seen == set(range(5))
    ds.set_epoch(3)
    again = ComokDataset(root, LoaderConfig(augment=None, normalize=False))
    again.set_epoch(3)
    assert int(ds[0][keys.CHAIN_INDEX]) == int(again[0][keys.CHAIN_INDEX])  # reproducible


def test_task_mixing_weights(tmp_path: Path) -> None:
    write(tmp_path / "ds", [synthetic_record(i) for i in range(2)])
    write(tmp_path / "ds", [synthetic_record(i, task="grasp") for i in range(8)], stream="grasp-train")
    ds = ComokDataset(tmp_path / "ds")
    assert len(ds) == 10
    cfg = LoaderConfig(task_weights={"mug_on_rack": 1.0, "grasp": 1.0}, augment=None)
    loader = make_loader(tmp_path / "ds", cfg, batch_size=100, num_samples=400)
    ids = torch.cat([b[keys.TASK_ID] for b in loader])
    share = float((ids == 3).double().mean())  # mug_on_rack: 2 of 10 samples, half the draws
    assert 0.4 < share < 0.6  # 4 sigma
    only = make_loader(tmp_path / "ds", LoaderConfig(task_weights={"grasp": 1.0}), batch_size=50, num_samples=100)
    assert all(bool((b[keys.TASK_ID] == 0).all()) for b in only)
    with pytest.raises(InvalidInputError, match="pour"):
        make_loader(tmp_path / "ds", LoaderConfig(task_weights={"pour": 1.0}))
    with pytest.raises(InvalidInputError, match="task_weights"):
        LoaderConfig(task_weights={"grasp": -1.0})


def test_object_weights_share_a_task_among_its_objects(tmp_path: Path) -> None:
    """Within a task, scenes weigh in proportion to their object's weight; each task keeps its share."""
    from dataclasses import replace

    racks = [replace(synthetic_record(i, task="grasp"), stage_manipulated=("gripper", "rack")) for i in range(4, 8)]
    write(tmp_path / "ds", [synthetic_record(i) for i in range(2)])
    write(tmp_path / "ds", [synthetic_record(i, task="grasp") for i in range(4)] + racks, stream="grasp-train")
    cfg = LoaderConfig(task_weights={"mug_on_rack": 1.0, "grasp": 1.0}, object_weights={"rack": 3.0}, augment=None)
    ds = ComokDataset(tmp_path / "ds", cfg)
    w = ds.sample_weights()
    task = np.array([ds.meta(i)["task"] for i in range(len(ds))])
    moved = np.array([ds.meta(i)["stages"][-1]["manipulated"] for i in range(len(ds))])
    assert w[task == "grasp"].sum() == pytest.approx(w[task == "mug_on_rack"].sum())  # the tasks' shares kept
    grasp_racks = w[(task == "grasp") & (moved == "rack")]
    grasp_mugs = w[(task == "grasp") & (moved == "mug")]
    assert len(grasp_racks) == len(grasp_mugs) == 4 and np.allclose(grasp_racks, 3 * grasp_mugs)
    plain = ComokDataset(tmp_path / "ds", replace(cfg, object_weights=None)).sample_weights()
    assert np.allclose(plain[task == "grasp"], plain[task == "grasp"][0])  # all alike without them
    with pytest.raises(InvalidInputError, match="object_weights"):
        LoaderConfig(object_weights={"box": 0.0})


def test_scene_object_is_the_moved_object_or_what_a_grasp_picks_up() -> None:
    from comok.data.schema import scene_object

    assert scene_object(("gripper",), ("box",)) == "box"
    assert scene_object(("gripper", "bottle"), ("bottle", "table")) == "bottle"
    assert scene_object(("gripper",), (None,)) == "-"


def test_worker_processes_give_the_same_batches(single: Path) -> None:
    a = list(make_loader(single, LoaderConfig(), batch_size=4, num_workers=0))
    b = list(make_loader(single, LoaderConfig(), batch_size=4, num_workers=2))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x[keys.POINTS], y[keys.POINTS]) and torch.equal(x[keys.T_ACTION_SEQ], y[keys.T_ACTION_SEQ])


def test_corrupt_shard_stops_the_loader(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write(root, [synthetic_record(i) for i in range(2)])
    path = next(p for p in (root / SHARDS).rglob("points/c/*/*/*") if p.is_file())
    data = bytearray(path.read_bytes())
    data[3] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptShardError, match="mug_on_rack-train-00000000"):
        ComokDataset(root)
