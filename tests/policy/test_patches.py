"""Local point patches of each pose (``PolicyConfig.pose_patch``): which points a pose reads, in
which frame, and that switching them on starts as the model without them."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy
from comok.policy.patches import ANCHORS, HIDDEN, CloudIndex, PosePatchEncoder, gather_patches, patch_moments
from comok.policy.trainer import load_extended
from tests.policy.synthetic import TINY, random_inputs
from tests.policy.test_model import assert_padding_invisible, model, poses, run

OFFSET = 0.1
ANCHOR_POINTS = torch.tensor(ANCHORS, dtype=torch.float64) * OFFSET


def one_pose(T: torch.Tensor) -> torch.Tensor:
    return T.reshape(1, 1, 1, 4, 4)


def test_patch_holds_the_nearest_points_in_the_pose_frame() -> None:
    """A pose at a known place and turn reads the points near each anchor at their coordinates in
    its own frame; points out of an anchor's reach are masked, invalid points never picked."""
    gen = torch.Generator().manual_seed(0)
    T = se3.random_se3(translation_std=0.5, generator=gen, dtype=torch.float64)
    R, t = T[:3, :3], T[:3, 3]
    near_local = torch.tensor([[0.01, 0.12, 0.0], [0.0, -0.115, 0.02], [0.0, 0.0, -0.13]], dtype=torch.float64)
    far_local = torch.tensor([[0.0, 0.5, 0.0], [0.3, 0.0, 0.0]], dtype=torch.float64)
    hidden_local = torch.tensor([[0.0, 0.1, 0.0]], dtype=torch.float64)  # on the +y anchor, but invalid
    local = torch.cat((near_local, far_local, hidden_local))
    points = (t + local @ R.T)[None]
    valid = torch.tensor([[True] * 5 + [False]])
    got, mask = gather_patches(CloudIndex(points, valid), one_pose(T), ANCHOR_POINTS, 2, OFFSET)
    got, mask = got[0, 0, 0], mask[0, 0, 0]  # (A, k, 3), (A, k)
    for a, want in ((1, near_local[0]), (2, near_local[1]), (3, near_local[2])):
        assert mask[a, 0]
        assert torch.allclose(got[a, 0], want, atol=1e-12)
    assert not mask[0].any()  # nothing valid within 0.1 of the origin: the near points lie 0.115+ away
    assert not mask[1, 1] and not mask[2, 1]  # each side's second nearest is out of reach
    for a in range(4):
        for j in range(2):
            if mask[a, j]:
                assert not torch.allclose(got[a, j], hidden_local[0])


def test_patches_move_with_the_scene_and_the_pose() -> None:
    """Turning and shifting the cloud and the poses together leaves every patch unchanged."""
    gen = torch.Generator().manual_seed(1)
    points = 0.3 * torch.randn(1, 400, 3, generator=gen, dtype=torch.float64)
    valid = torch.rand(1, 400, generator=gen) > 0.1
    T = se3.random_se3(1, 2, 3, translation_std=0.2, generator=gen, dtype=torch.float64)
    G = se3.random_se3(translation_std=1.0, generator=gen, dtype=torch.float64)
    moved_points = points @ G[:3, :3].T + G[:3, 3]
    a, ma = gather_patches(CloudIndex(points, valid), T, ANCHOR_POINTS, 8, OFFSET)
    b, mb = gather_patches(CloudIndex(moved_points, valid), G @ T, ANCHOR_POINTS, 8, OFFSET)
    assert torch.equal(ma, mb)
    assert ma.any()
    assert torch.allclose(a[ma], b[mb], atol=1e-10)


def test_encoder_reads_zero_where_no_point_is_in_reach() -> None:
    """Before the zero-started projection, an anchor in free space reads zeros and one next to
    points does not."""
    enc = PosePatchEncoder(16, 4, OFFSET, "pointnet")
    points = torch.tensor([[[0.0, 0.1, 0.0], [0.0, 0.11, 0.01]]])
    cloud = CloudIndex(points, torch.ones(1, 2, dtype=torch.bool))
    T = one_pose(torch.eye(4))
    _, mask = gather_patches(cloud, T, enc.anchors, 4, OFFSET)
    assert mask[0, 0, 0, 1].all() and not mask[0, 0, 0, 2].any()

    def read_anchor(a: int) -> torch.Tensor:
        """The output with the projection reading anchor ``a``'s first 16 features."""
        weight = torch.zeros(16, 4 * HIDDEN)
        weight[:, a * HIDDEN : a * HIDDEN + 16] = torch.eye(16)
        with torch.no_grad():
            enc.out.weight.copy_(weight)
            return enc(cloud, T)

    assert torch.equal(read_anchor(2), torch.zeros(1, 1, 1, 16))  # -y: free space
    assert read_anchor(1).abs().sum() > 0


@pytest.mark.parametrize("encoder", ["moments", "pointnet"])
def test_pose_patch_starts_as_the_model_without_it_and_reads_the_points(encoder: str) -> None:
    m, x = model(), random_inputs(2)
    T, s = poses()
    T = T.clone()
    T[..., :3, 3] = 0.4 * T[..., :3, 3]  # poses among the blobs, so that patches hold points
    v = run(m, x, T, s)
    patched = ComokPolicy(replace(TINY, pose_patch=True, patch_offset=0.3, patch_encoder=encoder)).eval()
    load_extended(patched, m)
    assert torch.allclose(run(patched, x, T, s), v, atol=1e-5)
    assert patched.patch is not None
    with torch.no_grad():
        patched.patch.out.weight.normal_(generator=torch.Generator().manual_seed(2))
    assert not torch.allclose(run(patched, x, T, s), v, atol=1e-4)
    assert_padding_invisible(patched, x, T, s)


def test_patch_settings_are_validated() -> None:
    with pytest.raises(InvalidInputError, match="patch_offset"):
        PolicyConfig(pose_patch=True, patch_offset=0.0)
    with pytest.raises(InvalidInputError, match="patch_points"):
        PolicyConfig(pose_patch=True, patch_points=0)
    with pytest.raises(InvalidInputError, match="valid: \\['moments', 'pointnet'\\]"):
        PolicyConfig(pose_patch=True, patch_encoder="voxels")


def test_tree_and_dense_neighbours_agree() -> None:
    """The k-d tree (CPU) and the dense ``topk`` pick the same points within reach."""
    gen = torch.Generator().manual_seed(5)
    points = torch.randn(2, 600, 3, generator=gen) * 0.3
    valid = torch.rand(2, 600, generator=gen) > 0.2
    valid[1] = False  # a scene with no valid point finds nothing
    queries = torch.randn(2, 50, 3, generator=gen) * 0.3
    tree = CloudIndex(points, valid)
    assert tree.trees is not None
    a_idx, a_in = tree.nearest_within(queries, 8, 0.12)
    b_idx, b_in = CloudIndex(points, valid, tree=False).nearest_within(queries, 8, 0.12)
    assert torch.equal(a_in, b_in)
    assert a_in[0].any() and not a_in[0].all() and not a_in[1].any()
    assert torch.equal(a_idx[a_in], b_idx[b_in])
    assert valid[0][a_idx[0][a_in[0]]].all()


def test_moments_of_a_patch() -> None:
    """Nearest point, distance, share in reach, mean and second moment of one anchor's patch, in
    units of the reach; an anchor with no point in reach reads the nearest at 0 and distance 1."""
    anchors = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # the second anchor 1 m away: nothing in reach
    gen = torch.Generator().manual_seed(4)
    T = se3.random_se3(translation_std=0.5, generator=gen)
    local = torch.tensor([[0.0, 0.05, 0.0], [0.09, 0.0, 0.0], [0.5, 0.5, 0.5]])  # the third out of reach
    points = (T[:3, 3] + local @ T[:3, :3].T)[None]
    m = patch_moments(CloudIndex(points, torch.ones(1, 3, dtype=torch.bool)), one_pose(T), anchors, 3, 0.1)
    m = m[0, 0, 0]  # (2, 14)
    assert torch.allclose(m[0, :3], torch.tensor([0.0, 0.5, 0.0]), atol=1e-5)
    assert torch.isclose(m[0, 3], torch.tensor(0.5))
    assert torch.isclose(m[0, 4], torch.tensor(2 / 3))
    assert torch.allclose(m[0, 5:8], torch.tensor([0.45, 0.25, 0.0]), atol=1e-5)
    # upper triangle (xx, xy, xz, yy, yz, zz) of the mean u u^T of (0, 0.5, 0) and (0.9, 0, 0)
    assert torch.allclose(m[0, 8:], torch.tensor([0.405, 0.0, 0.0, 0.125, 0.0, 0.0]), atol=1e-5)
    assert torch.equal(m[1], torch.tensor([0.0, 0.0, 0.0, 1.0] + [0.0] * 10))


def reference_moments(local: torch.Tensor, mask: torch.Tensor, anchors: torch.Tensor, offset: float) -> torch.Tensor:
    """The moments of the module docstring, elementwise from each point's ``u``."""
    u = (local - anchors[:, None, :]) / offset
    w = mask.to(u.dtype)[..., None]
    n = w.sum(-2)
    nearest = u[..., 0, :] * mask[..., :1]
    dist = torch.where(mask[..., :1], nearest.norm(dim=-1, keepdim=True), torch.ones_like(n))
    x, y, z = u.unbind(-1)
    upper = torch.stack((x * x, x * y, x * z, y * y, y * z, z * z), dim=-1)
    means = (torch.cat((u, upper), dim=-1) * w).sum(-2) / n.clamp(min=1.0)
    return torch.cat((nearest, dist, n / mask.shape[-1], means), dim=-1)


@pytest.mark.parametrize("tree", [True, False])
def test_moments_match_the_elementwise_definition(tree: bool) -> None:
    """The matrix-product moments equal those computed point by point from the gathered patches
    (:func:`gather_patches`), for many poses over a cloud with invalid points, on both look-up paths."""
    gen = torch.Generator().manual_seed(5)
    points = 0.2 * torch.randn(2, 600, 3, generator=gen, dtype=torch.float64)
    valid = torch.rand(2, 600, generator=gen) > 0.2
    T = se3.random_se3(2, 5, 3, translation_std=0.15, generator=gen, dtype=torch.float64)
    cloud = CloudIndex(points, valid, tree=tree)
    got = patch_moments(cloud, T, ANCHOR_POINTS, 8, OFFSET)
    want = reference_moments(*gather_patches(cloud, T, ANCHOR_POINTS, 8, OFFSET), ANCHOR_POINTS, OFFSET)
    assert 0.1 < float(want[..., 4].mean()) < 0.9  # partly filled patches, so the sums are exercised
    assert torch.allclose(got, want, atol=1e-10)
