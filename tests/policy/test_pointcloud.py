"""The point tokenizer's geometry: farthest-point sampling, region grouping, Fourier features."""

from __future__ import annotations

import math

import torch

from comok.policy import pointcloud
from comok.policy.pointcloud import PointTokenizer, farthest_point_sampling, fourier_features, make_grouping
from tests.policy.synthetic import TINY, box_faces, frame_angle, off_faces, random_inputs


def two_clusters(n: int = 100, seed: int = 0) -> torch.Tensor:
    """``(1, 2n, 3)``: a tight blob at -x of ``n`` points, then one at +x."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 3, generator=gen) * 0.05 + torch.tensor([-1.0, 0.0, 0.0])
    b = torch.randn(n, 3, generator=gen) * 0.05 + torch.tensor([1.0, 0.0, 0.0])
    return torch.cat((a, b))[None]


def test_fps_spreads_over_both_clusters() -> None:
    pts = two_clusters()
    idx = farthest_point_sampling(pts, torch.ones(1, 200, dtype=torch.bool), 6)
    assert idx.shape == (1, 6)
    assert len(set(idx[0].tolist())) == 6  # distinct while enough points exist
    assert (idx < 100).any() and (idx >= 100).any()
    # greedy FPS: the second pick is in the other cluster than the first
    assert (int(idx[0, 0]) < 100) != (int(idx[0, 1]) < 100)
    # the picks are spread: their smallest pairwise distance is far above the blobs' point spacing
    chosen = pts[0, idx[0]]
    d = torch.cdist(chosen, chosen) + torch.eye(6) * 1e9
    assert float(d.min()) > 0.05


def test_fps_never_picks_an_invalid_point() -> None:
    gen = torch.Generator().manual_seed(3)
    pts = torch.randn(3, 64, 3, generator=gen)
    valid = torch.rand(3, 64, generator=gen) < 0.4
    pts[~valid] *= 100.0  # far away: the farthest points, if they counted
    for m in (1, 8, int(valid.sum(1).min())):
        idx = farthest_point_sampling(pts, valid, m)
        assert bool(valid.gather(1, idx).all()), m
    # only one valid point: every pick repeats it; none valid: index 0
    one = torch.zeros(2, 64, dtype=torch.bool)
    one[0, 17] = True
    idx = farthest_point_sampling(pts[:2], one, 5)
    assert idx[0].tolist() == [17] * 5 and idx[1].tolist() == [0] * 5


def test_fps_with_more_picks_than_valid_points_repeats_valid_ones() -> None:
    pts = two_clusters(n=10)
    valid = torch.zeros(1, 20, dtype=torch.bool)
    valid[0, [2, 5, 13]] = True
    idx = farthest_point_sampling(pts, valid, 8)
    assert set(idx[0].tolist()) == {2, 5, 13}


def test_fps_numpy_loop_matches_the_torch_loop() -> None:
    """The CPU path (NumPy) picks exactly the indices of the torch loop other devices run, with
    masked points, exact ties (a grid) and rows of unequal valid counts."""
    gen = torch.Generator().manual_seed(5)
    grid = torch.stack(torch.meshgrid(*(torch.arange(6.0),) * 3, indexing="ij"), -1).reshape(1, -1, 3)
    clouds = [
        torch.rand(4, 300, 3, generator=gen),
        grid.expand(2, -1, -1).contiguous(),
        torch.randn(3, 50, 3, generator=gen).double(),
        torch.rand(1, 300, 3, generator=gen),  # one row: the lone-scene loop
        grid.clone(),
    ]
    for pts in clouds:
        valid = torch.rand(pts.shape[:2], generator=gen) < 0.7
        if len(pts) > 1:
            valid[-1] = False  # a row with no valid point
        for m in (1, 16, 80):
            fast = farthest_point_sampling(pts, valid, m)
            torch_loop = pointcloud._fps_torch(*pointcloud._fps_start(pts, valid), m)
            assert fast.dtype == torch.long and torch.equal(fast, torch_loop), (pts.shape, m)
    lone, none = torch.rand(1, 20, 3, generator=gen), torch.zeros(1, 20, dtype=torch.bool)
    assert torch.equal(farthest_point_sampling(lone, none, 4), torch.zeros(1, 4, dtype=torch.long))


def test_grouping_shapes_regions_and_empty_tokens() -> None:
    x = random_inputs(batch=2, points=256)
    g = make_grouping(TINY, x.points, x.point_mask, x.regions)
    R, G = 2 * TINY.s_max, TINY.groups_per_region
    T = TINY.groups_all + R * G
    assert g.centre.shape == (2, T) and g.token_mask.shape == (2, T)
    assert g.neighbours.shape == (2, T, TINY.group_size) and g.neighbour_mask.shape == g.neighbours.shape
    regions = x.regions & x.point_mask[:, None]  # (B, R, P)
    for b in range(2):
        # whole-cloud tokens: centres and neighbours among the valid points
        whole = slice(0, TINY.groups_all)
        assert bool(x.point_mask[b, g.centre[b, whole]].all())
        assert bool(x.point_mask[b, g.neighbours[b, whole]][g.neighbour_mask[b, whole]].all())
        for r in range(R):
            tok = slice(TINY.groups_all + r * G, TINY.groups_all + (r + 1) * G)
            if regions[b, r].any():
                assert bool(g.token_mask[b, tok].all())
                assert bool(regions[b, r, g.centre[b, tok]].all()), r
                inside = regions[b, r, g.neighbours[b, tok]]
                assert bool(inside[g.neighbour_mask[b, tok]].all()), r
                assert bool(g.neighbour_mask[b, tok].all())  # every region here has >= group_size points
            else:
                assert not bool(g.token_mask[b, tok].any()), r
                assert not bool(g.neighbour_mask[b, tok].any()), r
    # the layout's empty regions: stage 0 o_manipulated (gripper) and both of stage 2 (padded)
    empty = [r for r in range(R) if not regions[0, r].any()]
    assert empty == [0, 4, 5]


def test_region_smaller_than_a_group_masks_the_missing_neighbours() -> None:
    x = random_inputs(batch=1, points=256)
    x.env[0, 1] = False
    x.env[0, 1, [3, 9, 40]] = True  # three mug points as stage 1's o_env
    g = make_grouping(TINY, x.points, x.point_mask, x.regions)
    tok = slice(TINY.groups_all + 3 * TINY.groups_per_region, TINY.groups_all + 4 * TINY.groups_per_region)
    assert bool(g.token_mask[0, tok].all())
    assert g.neighbour_mask[0, tok].sum(-1).tolist() == [3] * TINY.groups_per_region
    assert set(g.neighbours[0, tok][g.neighbour_mask[0, tok]].tolist()) == {3, 9, 40}


def test_tokenizer_gives_finite_tokens_with_empty_regions() -> None:
    torch.manual_seed(0)
    x = random_inputs(batch=2, points=128)
    g = make_grouping(TINY, x.points, x.point_mask, x.regions)
    tokens, mask = PointTokenizer(TINY)(x.points, g)
    assert tokens.shape == (2, TINY.groups_all + 2 * TINY.s_max * TINY.groups_per_region, TINY.width)
    assert bool(torch.isfinite(tokens).all()) and torch.equal(mask, g.token_mask)


def test_fourier_features_shape_and_values() -> None:
    x = torch.tensor([[0.25, -0.5, 1.0]]).expand(4, 5, 3)
    f = fourier_features(x, 6)
    assert f.shape == (4, 5, 2 * 3 * 6)
    # layout: sines of (dim 0 band 0..5, dim 1 band 0..5, ...), then the cosines
    assert math.isclose(float(f[0, 0, 0]), math.sin(math.pi * 0.25), abs_tol=1e-6)
    assert math.isclose(float(f[0, 0, 1]), math.sin(2 * math.pi * 0.25), abs_tol=1e-6)
    assert math.isclose(float(f[0, 0, 6]), math.sin(math.pi * -0.5), abs_tol=1e-6)
    assert math.isclose(float(f[0, 0, 18]), math.cos(math.pi * 0.25), abs_tol=1e-6)
    assert torch.allclose(f[..., :18] ** 2 + f[..., 18:] ** 2, torch.ones(4, 5, 18), atol=1e-6)


def test_faces_frame_lines_up_with_a_box_whose_two_faces_look_alike() -> None:
    """A square box seen from a corner: its two side faces' doubled angles cancel, so the
    principal axis is whatever is left over; the faces frame lies on a face."""
    for yaw in (-0.9, -0.2, 0.35, 1.1):
        pts = box_faces(0.1, 0.1, yaw)
        shapes = pointcloud.region_patch_shapes(pts, torch.ones(pts.shape[:2], dtype=torch.bool))
        _, strength = pointcloud.faces_yaw(shapes[0])
        assert float(strength) >= pointcloud.FACES_MIN_STRENGTH
        assert off_faces(frame_angle(pointcloud.canonical_faces_yaw(shapes)[0]), yaw) < 1.5
    # and the principal axis alone misses the faces of at least one of them by far
    misses = []
    for yaw in (-0.9, -0.2, 0.35, 1.1):
        pts = box_faces(0.1, 0.1, yaw)
        shapes = pointcloud.region_patch_shapes(pts, torch.ones(pts.shape[:2], dtype=torch.bool))
        misses.append(off_faces(frame_angle(pointcloud.canonical_yaw(shapes.mean(1))[0]), yaw))
    assert max(misses) > 10


def test_faces_frame_of_a_long_box_keeps_the_long_axis() -> None:
    """Of the four turns onto the faces, the one nearest the principal axis: x along the long side."""
    yaw = 0.6
    pts = box_faces(0.3, 0.06, yaw)
    shapes = pointcloud.region_patch_shapes(pts, torch.ones(pts.shape[:2], dtype=torch.bool))
    faces = frame_angle(pointcloud.canonical_faces_yaw(shapes)[0])
    axis = frame_angle(pointcloud.canonical_yaw(shapes.mean(1))[0])
    long_axis = math.degrees(yaw)
    assert abs((faces - long_axis + 90) % 180 - 90) < 1.5  # along the long side, either way
    assert abs((faces - axis + 90) % 180 - 90) < 5


def test_faces_frame_of_a_round_region_is_the_principal_axis() -> None:
    """An elliptic cylinder has no faces square to each other: the strength is low and the frame
    is canonical_yaw's, exactly."""
    gen = torch.Generator().manual_seed(1)
    phi, z = torch.rand(1500, generator=gen) * 2 * math.pi, torch.rand(1500, generator=gen) * 0.1
    pts = torch.stack((0.08 * torch.cos(phi), 0.05 * torch.sin(phi), z), -1)[None]
    shapes = pointcloud.region_patch_shapes(pts, torch.ones(1, 1500, dtype=torch.bool))
    _, strength = pointcloud.faces_yaw(shapes[0])
    assert float(strength) < pointcloud.FACES_MIN_STRENGTH
    assert torch.equal(pointcloud.canonical_faces_yaw(shapes), pointcloud.canonical_yaw(shapes.mean(1)))


def test_faces_frame_turns_with_the_region() -> None:
    """Turning the points by phi turns the faces frame by phi, up to the half turn an axis leaves
    open; an empty region gives the identity."""
    pts = box_faces(0.12, 0.1, 0.3)
    valid = torch.ones(pts.shape[:2], dtype=torch.bool)
    base = frame_angle(pointcloud.canonical_faces_yaw(pointcloud.region_patch_shapes(pts, valid))[0])
    for phi in (0.25, 1.0, 2.2):
        c, s = math.cos(phi), math.sin(phi)
        turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        turned = frame_angle(pointcloud.canonical_faces_yaw(pointcloud.region_patch_shapes(pts @ turn.T, valid))[0])
        assert abs((turned - base - math.degrees(phi) + 90) % 180 - 90) < 0.1
    empty = pointcloud.region_patch_shapes(pts, torch.zeros_like(valid))
    assert torch.allclose(pointcloud.canonical_faces_yaw(empty)[0], torch.eye(3))
