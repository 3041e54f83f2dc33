"""``comok predict``: a labelled cloud from any sensor + a sentence -> a valid chain file; bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from comok.action import load_chains
from comok.cli.main import main
from comok.planning.grasp_check import chain_clearance
from comok.planning.task_planner import SentencePlanner
from comok.policy.checkpoint import load_default_policy
from comok.policy.observation import batch_from_cloud, support_mask
from comok.sensors import PointCloud


def tabletop(n_table: int = 6000, seed: int = 0, labelled: bool = True) -> PointCloud:
    """A mug-and-rack scene as another sensor might give it: a noisy table plane, two blobs."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.4, 0.4, (n_table, 2)), rng.normal(0, 0.002, n_table)]
    mug = rng.normal(size=(800, 3)) * (0.035, 0.035, 0.045) + (0.1, -0.1, 0.05)
    rack = np.c_[rng.normal(-0.15, 0.01, 900), rng.normal(0.15, 0.01, 900), rng.uniform(0.0, 0.3, 900)]
    points = np.concatenate([table, mug, rack]).astype(np.float32)
    instance = np.repeat(np.arange(3, dtype=np.int32), [n_table, 800, 900])
    return PointCloud(
        points,
        instance if labelled else np.full(len(points), -1, np.int32),
        ("table", "mug", "rack") if labelled else (),
    )


def test_predict_writes_valid_chains(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cloud_file = tabletop().save_npz(tmp_path / "scene.npz")
    out = tmp_path / "chains.json"
    args = ["predict", "--cloud", str(cloud_file), "--task", "hang the mug on the rack", "--out", str(out)]
    assert (
        main([*args, "--candidates", "6", "--steps", "4", "--no-grasp-check", "--no-place-check", "--no-env-check"])
        == 0
    )
    chains = load_chains(out)
    assert len(chains) == 6 and [s.manipulated for s in chains.candidates[0].stages] == ["gripper", "mug"]
    assert [s.num_frames for s in chains.candidates[0].stages] == [2, 3]
    scores = [c.score for c in chains.candidates]
    assert scores == sorted(scores, reverse=True)
    assert "mug_on_rack" in capsys.readouterr().out
    # With the grasp check (on by default) the same candidates come ordered by their grasps'
    # clearance; the env check, which may move some behind, is off here to see the grasp check alone
    assert main([*args, "--candidates", "6", "--steps", "4", "--no-env-check"]) == 0
    checked = load_chains(out).candidates
    assert sorted(c.score for c in checked) == sorted(scores)
    clearance = [chain_clearance(c, tabletop().points) for c in checked]
    assert clearance == sorted(clearance, reverse=True)
    out_text = capsys.readouterr().out
    assert "grasp check:" in out_text and "release check: 0 blocked" in out_text  # nothing but table and rack
    # ranked by the last step instead: the same candidates (the same seed), scored otherwise
    assert main([*args, "--candidates", "6", "--steps", "4", "--ranking", "last_step"]) == 0
    fast = load_chains(out).candidates
    assert sorted(c.score for c in fast) != sorted(scores)
    assert sorted(round(c.stages[1].T_action_seq[-1][0, 3], 6) for c in fast) == sorted(
        round(c.stages[1].T_action_seq[-1][0, 3], 6) for c in checked
    )


def test_support_is_found_without_labels_and_the_cloud_is_resampled() -> None:
    cloud = tabletop(labelled=False)
    mask = support_mask(cloud)
    assert mask[:6000].mean() > 0.95 and mask[6000:].mean() < 0.2
    policy = load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan("hang the mug on the rack")
    batch, resampled = batch_from_cloud(tabletop(n_table=40000), plan, 3, 3, num_points=2048)
    assert batch["points"].shape == (1, 2048, 3) and len(resampled) == 2048
    assert (resampled.instance == 0).sum() == 512  # the table capped at 25%
    assert float(batch["points"].abs().max()) <= 1.0 + 1e-5
    with pytest.raises(Exception, match="no points labelled 'mug'"):
        batch_from_cloud(cloud, plan, 3, 3)


def test_bad_inputs_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tabletop().save_npz(tmp_path / "scene.npz")
    nan = tmp_path / "nan.npz"
    points = tabletop().points.copy()
    points[5] = np.nan
    np.savez(nan, points=points)
    empty = tmp_path / "empty.npz"
    np.savez(empty, points=np.zeros((0, 3), np.float32))
    cases = [
        (tmp_path / "missing.npz", "hang the mug on the rack", "does not exist"),
        (nan, "hang the mug on the rack", "NaN"),
        (empty, "hang the mug on the rack", "empty"),
        (good, "bake a cake", "no known task"),
    ]
    for cloud, sentence, message in cases:
        assert main(["predict", "--cloud", str(cloud), "--task", sentence, "--out", str(tmp_path / "o.json")]) == 2
        err = capsys.readouterr().err
        assert "comok predict: error" in err and message in err, err
    out = str(tmp_path / "o.json")
    assert (
        main(["predict", "--cloud", str(good), "--task", "hang the mug on the rack", "--out", out, "--ranking", "best"])
        == 2
    )
    assert "choose one of auto, learned, renoise, last_step" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def _unlabelled_sim_cloud(seed: int = 2, second_mug: bool = False) -> tuple[PointCloud, np.ndarray]:
    """A held-out mug-on-rack scene's cloud without labels, and the true mug mask."""
    from comok.execution.episode import unlabelled
    from comok.worlds.tasks import sample_scene
    from comok.worlds.world import default_cameras

    cloud = sample_scene("mug_on_rack", seed, arm=True).world.observe(default_cameras())
    mug = cloud.instance == cloud.names.index("mug")
    if second_mug:  # the same mug again, 20 cm further along x (clear of the rack)
        extra = cloud.select(mug)
        cloud = cloud.concat(PointCloud(extra.points + np.float32([0.2, 0.0, 0.0]), extra.instance, extra.names))
        mug = np.concatenate([mug, np.ones(len(extra), bool)])
    return unlabelled(cloud), mug


def test_grounding_finds_the_regions_of_an_unlabelled_cloud(tmp_path: Path) -> None:
    from comok.policy.grounding_train import default_grounder

    grounder = default_grounder()
    assert grounder is not None
    cloud, mug = _unlabelled_sim_cloud()
    policy = load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan("hang the mug on the rack")
    with pytest.raises(Exception, match="no points labelled 'mug'"):
        batch_from_cloud(cloud, plan, 3, 3)
    batch, resampled = batch_from_cloud(cloud, plan, 3, 3, seed=0, grounder=grounder)
    # the grounded o_env of the grasp stage is the mug: compare with the true mug points after resampling
    from scipy.spatial import cKDTree

    near_mug = mug[cKDTree(cloud.points).query(resampled.points)[1]]  # resampled points are cloud points
    found = batch["env_mask"][0, 0].numpy()
    assert (found & near_mug).sum() / max((found | near_mug).sum(), 1) > 0.6
    out = tmp_path / "chains.json"
    args = ["predict", "--cloud", str(cloud.save_npz(tmp_path / "c.npz")), "--task", "hang the mug on the rack"]
    assert main([*args, "--out", str(out), "--candidates", "4", "--steps", "4"]) == 0
    assert len(load_chains(out)) == 4


def test_two_mugs_give_two_region_hypotheses() -> None:
    from comok.policy.grounding_train import default_grounder
    from comok.policy.observation import region_hypotheses
    from comok.policy.predict import predict_cloud
    from comok.policy.sampler import SamplerConfig

    grounder = default_grounder()
    cloud, _ = _unlabelled_sim_cloud(second_mug=True)
    policy = load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan("hang the mug on the rack")
    assert region_hypotheses(cloud, plan, grounder) == 2
    chains = predict_cloud(policy, cloud, plan, SamplerConfig(num_candidates=3, steps=3), 0, grounder)
    assert len(chains) == 6
    grasp_x = sorted(float(c.stages[0].T_action_seq[-1, 0, 3]) for c in chains)
    assert grasp_x[-1] - grasp_x[0] > 0.1  # candidates on both mugs


def test_grounded_regions_label_the_cloud_for_the_checks() -> None:
    """One mug: ``predict_cloud`` hands back the policy's resampled cloud labelled with the grounded
    regions (what the env and release checks read); two mugs: nothing, each candidate has its own."""
    from comok.policy.grounding_train import default_grounder
    from comok.policy.observation import region_cloud
    from comok.policy.predict import predict_cloud
    from comok.policy.sampler import SamplerConfig

    grounder = default_grounder()
    policy = load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan("hang the mug on the rack")
    cloud, _ = _unlabelled_sim_cloud()
    batch, resampled = batch_from_cloud(cloud, plan, 3, 3, seed=0, grounder=grounder)
    labelled = region_cloud(batch, resampled, plan)
    assert set(labelled.names) == {"mug", "rack"} and len(labelled) == len(resampled)
    assert np.array_equal(labelled.mask("mug"), batch["manipulated_mask"][0, 1].numpy())  # stage 2 moves the mug
    rack = batch["env_mask"][0, 1].numpy() & ~labelled.mask("mug")
    assert np.array_equal(labelled.mask("rack"), rack) and rack.any()
    regions: list[PointCloud] = []
    predict_cloud(policy, cloud, plan, SamplerConfig(num_candidates=2, steps=2), 0, grounder, regions)
    assert len(regions) == 1 and np.array_equal(regions[0].instance, labelled.instance)
    two, _ = _unlabelled_sim_cloud(second_mug=True)
    regions = []
    predict_cloud(policy, two, plan, SamplerConfig(num_candidates=2, steps=2), 0, grounder, regions)
    assert regions == []


def test_an_unlabelled_table_is_the_support_plane() -> None:
    """A placement plan on a cloud that labels the object but not the table: the table region is
    the support plane found geometrically (the grounding model is not asked for it)."""
    cloud = tabletop()
    names = ("unused", "box", "rack")  # the blobs: a box and a rack; the table's points unlabelled
    cloud = PointCloud(cloud.points, np.where(cloud.instance == 0, -1, cloud.instance), names)
    policy = load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan("place the box stably on the table", objects=("box",))
    assert plan.stages[-1].env == "table"
    batch, resampled = batch_from_cloud(cloud, plan, 3, 3, num_points=2048)
    env = batch["env_mask"][0, len(plan.stages) - 1].numpy()
    assert np.array_equal(env, support_mask(resampled)) and env.any()
    blobs = resampled.instance >= 1
    assert env[~blobs].mean() > 0.95 and env[blobs].mean() < 0.2  # the table, hardly the box or rack
