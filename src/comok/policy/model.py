"""The policy network: scene encoder (point + text tokens) and the pose-token denoiser.

Pose-token layout: ``L = s_max * (1 + k_max)`` slots, slot ``s * (1 + k_max) + j`` holds stage
``s``'s ``T_affordance`` (``j = 0``) or frame ``j - 1`` of its ``T_action_seq``. A slot is real when
its stage exists, its frame exists, and (for ``j = 0``) the stage is not a gripper stage (a
gripper's affordance is the TCP, known, not predicted). Padded slots are never attended to and
carry no loss, so they cannot change a real slot's output.

Interface (``B`` scenes, ``N`` candidates or noise draws per scene):

======================  ===================  ==================================================
input                   shape                meaning
======================  ===================  ==================================================
points                  (B, P, 3) float      cloud, normalised scene units
point_mask              (B, P) bool          points that exist (padding and invalid returns false)
manipulated, env        (B, S, P) bool       each stage's o_manipulated / o_env points
task_text               (B, 384) float       global task sentence embedding
stage_text              (B, S, 384) float    sub-task sentence embeddings (zeros when padded)
stage_mask              (B, S) bool          stage exists
frame_mask              (B, S, K) bool       frame exists
is_gripper, deformable  (B, S) bool          stage kind
T (noisy poses)         (B, N, L, 4, 4)      pose tokens in the layout above
s (noise level)         (B, N)               one level per chain
output v                (B, N, L, 6)         normalised denoising vector (diffusion module)
======================  ===================  ==================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import torch
from torch import nn

from comok.geometry.so3 import rot6d_to_rotmat, rotmat_to_rot6d, so3_exp, so3_log
from comok.policy.config import PolicyConfig
from comok.policy.diffusion import NoiseSchedule
from comok.policy.layers import DecoderLayer, EncoderLayer
from comok.policy.moved import MovedObjectEncoder, MovedObjects, moved_objects
from comok.policy.patches import CloudIndex, PosePatchEncoder
from comok.policy.pointcloud import (
    SHAPE_ENTRIES,
    Grouping,
    PointTokenizer,
    canonical_faces_yaw,
    canonical_yaw,
    fourier_features,
    group_shapes,
    make_grouping,
    region_patch_shapes,
    region_shapes,
    shape_entries,
)
from comok.policy.tracing import NetworkTraces


@dataclass
class PolicyInputs:
    """What the network sees of one batch of scenes (shapes in the module docstring)."""

    points: torch.Tensor
    point_mask: torch.Tensor
    manipulated: torch.Tensor
    env: torch.Tensor
    task_text: torch.Tensor
    stage_text: torch.Tensor
    stage_mask: torch.Tensor
    frame_mask: torch.Tensor
    is_gripper: torch.Tensor
    deformable: torch.Tensor

    grouping: Grouping | None = None  # computed by the model when missing

    @property
    def regions(self) -> torch.Tensor:
        """``(B, 2 S, P)``: o_manipulated_0, o_env_0, o_manipulated_1, ... (empty for padded stages)."""
        both = torch.stack((self.manipulated, self.env), dim=2) & self.stage_mask[:, :, None, None]
        return both.flatten(1, 2)

    def to(self, device: torch.device | str) -> PolicyInputs:
        return replace(
            self,
            **{name: t.to(device) for name, t in self._tensors().items()},
            grouping=_map_grouping(self.grouping, lambda t: t.to(device)),
        )

    def index(self, rows: torch.Tensor | slice) -> PolicyInputs:
        return replace(
            self,
            **{name: t[rows] for name, t in self._tensors().items()},
            grouping=_map_grouping(self.grouping, lambda t: t[rows]),
        )

    def _tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "grouping"}


def _map_grouping(g: Grouping | None, fn: Callable[[torch.Tensor], torch.Tensor]) -> Grouping | None:
    return None if g is None else Grouping(**{f.name: fn(getattr(g, f.name)) for f in fields(g)})


@dataclass
class SceneMemory:
    """The encoder's output, reused for every denoising step of a scene."""

    tokens: torch.Tensor  # (B, T, W)
    kv: list[torch.Tensor]  # per decoder layer, the projected scene tokens
    cross_allowed: torch.Tensor | None  # (B, 1, T) bool, or (B, L, T) with stage attention masks; None: all
    pose_context: torch.Tensor  # (B, L, W)
    pose_valid: torch.Tensor  # (B, L) bool
    point_centres: torch.Tensor | None = None  # (B, Tp, 3): the point tokens' centres (relative attention)
    point_shapes: torch.Tensor | None = None  # (B, Tp, 3, 3): their groups' covariance / trace
    slot_regions: torch.Tensor | None = None  # (B, L, 2, 3, 3): each slot's stage's regions' mean group shape
    canonical: torch.Tensor | None = None  # (B, 3, 3): the turn R_c from the scene's frame to the world (canonical_yaw)
    cloud: CloudIndex | None = None  # the points in the frame the network sees them in, indexed (pose_patch)
    moved: MovedObjects | None = None  # each stage's object anchors and the cloud without it (moved_object)
    slots: torch.Tensor | None = None  # (L',) the layout slots the poses stand for; None: all L

    def layout_slots(self) -> torch.Tensor:
        """``(L',)``: the layout slot of each pose this memory's poses fill (all ``L`` when not compacted)."""
        if self.slots is not None:
            return self.slots
        return torch.arange(self.pose_valid.shape[1], device=self.pose_valid.device)


def pose_valid(
    cfg: PolicyConfig, stage_mask: torch.Tensor, frame_mask: torch.Tensor, is_gripper: torch.Tensor
) -> torch.Tensor:
    """``(B, L)`` real pose slots (see the module docstring)."""
    aff = stage_mask & ~is_gripper
    return torch.cat((aff[..., None], frame_mask), dim=-1).flatten(1)


def pack_poses(T_affordance: torch.Tensor, T_action_seq: torch.Tensor) -> torch.Tensor:
    """``(..., S, 4, 4)`` and ``(..., S, K, 4, 4)`` -> pose tokens ``(..., S * (1 + K), 4, 4)``."""
    both = torch.cat((T_affordance[..., None, :, :], T_action_seq), dim=-3)  # (..., S, 1 + K, 4, 4)
    return both.flatten(-4, -3)


def unpack_poses(T: torch.Tensor, s_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`pack_poses`."""
    grid = T.reshape(*T.shape[:-3], s_max, -1, 4, 4)
    return grid[..., 0, :, :], grid[..., 1:, :, :]


def in_pose_frame(R: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """``R^T C R``: world-frame tensors ``C (..., 3, 3)`` seen from poses with rotations ``R``
    (broadcast against each other)."""
    return R.transpose(-1, -2) @ C @ R


def scene_turn(x: PolicyInputs, frame: str = "axis") -> torch.Tensor:
    """``(B, 3, 3)``: the turn ``R_c`` about z from the frame the network sees a scene in to the
    world's (``PolicyConfig.canonical_yaw``): of the last stage's o_env's
    :func:`region_patch_shapes`, :func:`canonical_yaw` of their mean (``frame="axis"``) or
    :func:`canonical_faces_yaw` (``"faces"``); the identity where that region is empty or
    isotropic in xy."""
    return region_turn(scene_region_shapes(x), frame)


def region_turn(shapes: torch.Tensor, frame: str) -> torch.Tensor:
    """``(B, G, 3, 3) -> (B, 3, 3)``: :func:`scene_turn` from a region's patch shapes."""
    return canonical_faces_yaw(shapes) if frame == "faces" else canonical_yaw(shapes.mean(1))


def scene_region_shapes(x: PolicyInputs) -> torch.Tensor:
    """``(B, AXIS_PATCHES, 3, 3)``: :func:`region_patch_shapes` of each scene's last stage's
    o_env, the region :func:`scene_turn` reads."""
    last = (x.stage_mask.sum(1) - 1).clamp(min=0)
    rows = torch.arange(x.points.shape[0], device=x.points.device)
    return region_patch_shapes(x.points, x.env[rows, last] & x.point_mask)


def pose_features(T: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4) -> (..., 9)``: translation and the first two rotation columns."""
    R = T[..., :3, :3]
    return torch.cat((T[..., :3, 3], R[..., :, 0], R[..., :, 1]), dim=-1)


def clean_estimate(
    T: torch.Tensor,
    sigma_r: torch.Tensor,
    f_t: torch.Tensor,
    f_r: torch.Tensor,
    sigma_data: float,
    body: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's raw outputs at noisy poses ``T`` read as ``(f (..., 3), R0_hat (..., 3, 3))``:
    the normalised translation step and the clean-rotation estimate; :func:`as_vector` makes the
    normalised denoising vector of them.

    Translation: ``f_t`` is the vector itself (noise prediction, which is well conditioned for
    translations). Rotation: a clean-rotation estimate with EDM-style preconditioning,
    ``R0_hat = GramSchmidt(c_skip rot6d(R_s) + c_out f_r)``, ``c_skip = sd^2 / (sigma^2 + sd^2)``,
    ``c_out = sigma sd / sqrt(sigma^2 + sd^2)`` (``sd`` = ``sigma_data`` [rad]), and the vector is
    ``log(R_s^T R0_hat) / sigma_r`` (``sigma_r (B, N)``: the schedule's rotation noise of each
    chain's level). At small noise the network thus outputs a world-frame correction of the noisy
    rotation, at large noise the clean rotation itself; asking it for
    ``log(R_s^T R_0) / sigma_r`` directly (a product of the input rotation with the one it must
    infer) does not train: on a memorisation task the rotation loss stays near 0.8 where this
    parameterisation reaches 0.1. Zero outputs give the zero vector (``R0_hat = R_s``).

    ``body = (u, w)`` ``(..., 6)`` (with ``pose_body``, ``relative_attention`` or ``region_shape``) adds a
    correction in the noisy pose's own frame: the translation vector gains ``R_s u`` and the
    estimate turns on the right, ``R0_hat exp(c_out w)``. What those options read is in that
    frame ("the slot runs 30 deg to my left"), and so is the step it implies; the world-frame
    outputs would need it multiplied by the pose's rotation first.
    """
    R_s = T[..., :3, :3]
    sigma = sigma_r[..., None, None].to(T.dtype)  # (B, N, 1, 1) against (B, N, L, 6)
    denom = torch.sqrt(sigma**2 + sigma_data**2)
    c_out = sigma * sigma_data / denom
    six = (sigma_data**2 / denom**2) * rotmat_to_rot6d(R_s) + c_out * f_r
    R0_hat = rot6d_to_rotmat(six)
    if body is not None:
        R0_hat = R0_hat @ so3_exp(c_out * body[..., 3:])
        f_t = f_t + (R_s @ body[..., :3, None])[..., 0]
    return f_t, R0_hat


def as_vector(T: torch.Tensor, sigma_r: torch.Tensor, f_t: torch.Tensor, R0_hat: torch.Tensor) -> torch.Tensor:
    """:func:`clean_estimate`'s outputs at poses ``T`` as the normalised denoising vector ``(f_t,
    log(R_s^T R0_hat) / sigma_r)`` ``(..., 6)``."""
    v_r = so3_log(T[..., :3, :3].transpose(-1, -2) @ R0_hat) / sigma_r[..., None, None].to(T.dtype)
    return torch.cat((f_t, v_r), dim=-1)


class ComokPolicy(nn.Module):
    """Scene encoder + pose-token denoiser (see the module docstring)."""

    slot_stage: torch.Tensor  # (L,) stage of each pose slot
    slot_index: torch.Tensor  # (L,) 0 affordance, 1 + j frame j

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.schedule = NoiseSchedule.for_policy(cfg)  # its rotation noise normalises the output
        W = cfg.width
        self.tokenizer = PointTokenizer(cfg)
        self.text_proj = nn.Linear(cfg.text_dim, W)
        self.text_kind = nn.Embedding(2, W)  # 0: global task, 1: sub-task
        self.encoder = nn.ModuleList(EncoderLayer(W, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.encoder_layers))
        self.encoder_norm = nn.LayerNorm(W)
        self.stage_embed = nn.Embedding(cfg.s_max, W)
        self.slot_embed = nn.Embedding(1 + cfg.k_max, W)
        self.count_embed = nn.Embedding(1 + cfg.k_max, W)  # frames of the stage
        self.kind_embed = nn.Embedding(3, W)  # object, gripper, deformable
        self.stage_text_proj = nn.Linear(cfg.text_dim, W)
        self.pose_in = nn.Sequential(nn.Linear(9, W), nn.GELU(), nn.Linear(W, W))
        self.pose_position: nn.Linear | None = None
        if cfg.pose_fourier:  # see PolicyConfig.pose_fourier; zero start keeps warm starts exact
            self.pose_position = nn.Linear(2 * 3 * cfg.fourier_bands, W)
            nn.init.zeros_(self.pose_position.weight)
            nn.init.zeros_(self.pose_position.bias)
        self.region_in: nn.Linear | None = None
        if cfg.region_shape:  # see PolicyConfig.region_shape; zero start keeps warm starts exact
            self.region_in = nn.Linear(2 * len(SHAPE_ENTRIES), W)
            nn.init.zeros_(self.region_in.weight)
            nn.init.zeros_(self.region_in.bias)
        self.patch: PosePatchEncoder | None = None
        if cfg.pose_patch:  # see PolicyConfig.pose_patch; zero start keeps warm starts exact
            self.patch = PosePatchEncoder(W, cfg.patch_points, cfg.patch_offset, cfg.patch_encoder)
        self.moved: MovedObjectEncoder | None = None
        if cfg.moved_object:  # see PolicyConfig.moved_object; zero start keeps warm starts exact
            self.moved = MovedObjectEncoder(W, cfg.k_max, cfg.moved_radius)
        self.level_in = nn.Sequential(nn.Linear(2 * cfg.fourier_bands, W), nn.GELU(), nn.Linear(W, W))
        relative_dim = 2 * 3 * cfg.fourier_bands + len(SHAPE_ENTRIES) if cfg.relative_attention else 0
        self.decoder = nn.ModuleList(
            DecoderLayer(W, cfg.heads, cfg.mlp_ratio, relative_dim) for _ in range(cfg.decoder_layers)
        )
        self.out_norm, self.out = nn.LayerNorm(W), nn.Linear(W, 9)  # translation (3), rotation (6D)
        nn.init.zeros_(self.out.weight)  # start as the zero denoiser
        nn.init.zeros_(self.out.bias)
        self.out_body: nn.Linear | None = None
        if cfg.pose_body or cfg.relative_attention or cfg.region_shape:  # clean_estimate's pose-frame step, zero start
            self.out_body = nn.Linear(W, 6)
            nn.init.zeros_(self.out_body.weight)
            nn.init.zeros_(self.out_body.bias)
        self.traces = NetworkTraces()  # the pose network traced for repeated inference calls (tracing module)
        slots = torch.arange(cfg.num_pose_tokens)
        self.register_buffer("slot_stage", slots // (1 + cfg.k_max), persistent=False)
        self.register_buffer("slot_index", slots % (1 + cfg.k_max), persistent=False)

    def encode(self, x: PolicyInputs, moved: bool = False) -> SceneMemory:
        """The scene memory of inputs ``x``; ``moved``: also the held objects' anchors and clouds
        (:mod:`comok.policy.moved`) when the network itself does not read them (for the ranking
        head), which leaves the network's output unchanged."""
        cfg = self.cfg
        B = x.points.shape[0]
        grouping = x.grouping or make_grouping(cfg, x.points, x.point_mask, x.regions)
        points, turn = x.points, None
        if cfg.canonical_yaw:  # the network sees p_c = R_c^T p; groups are unchanged (distances are)
            turn = scene_turn(x, cfg.canonical_frame)
            points = points @ turn
        point_tok, point_mask = self.tokenizer(points, grouping)
        kind = torch.tensor([0, 1], device=x.points.device)
        text_tok = torch.cat((self.text_proj(x.task_text)[:, None], self.text_proj(x.stage_text)), dim=1)
        text_tok = text_tok + self.text_kind(torch.cat((kind[:1], kind[1:].expand(cfg.s_max))))
        text_mask = torch.cat((torch.ones(B, 1, dtype=torch.bool, device=x.points.device), x.stage_mask), dim=1)
        tokens = torch.cat((point_tok, text_tok), dim=1)
        key_mask = torch.cat((point_mask, text_mask), dim=1)
        # the tokens no scene of the batch has (empty regions, padded stages) are dropped: nothing
        # attends to them, so nothing changes but the work, and a lone scene (sampling) is left
        # with no mask to apply
        kept = None if bool(key_mask.all(0).all()) else key_mask.any(0).nonzero().flatten()
        if kept is not None:
            tokens, key_mask = tokens[:, kept], key_mask[:, kept]
        allowed = None if bool(key_mask.all()) else key_mask[:, None, :]
        for layer in self.encoder:
            tokens = layer(tokens, allowed)
        tokens = self.encoder_norm(tokens)

        # per-slot context: stage, slot, frame count, kind, sub-task text
        valid = pose_valid(cfg, x.stage_mask, x.frame_mask, x.is_gripper)
        st, sl = self.slot_stage, self.slot_index
        counts = x.frame_mask.sum(-1)  # (B, S)
        kinds = torch.where(x.is_gripper, 1, torch.where(x.deformable, 2, 0))
        context = (
            self.stage_embed(st)[None]
            + self.slot_embed(sl)[None]
            + self.count_embed(counts[:, st])
            + self.kind_embed(kinds[:, st])
            + self.stage_text_proj(x.stage_text[:, st])
        )
        cross = allowed  # the keys every slot may see, or None for all
        if cfg.stage_attention_mask:
            stage = self.stage_allowed(point_tok.shape[1], text_tok.shape[1]).to(key_mask.device)
            cross = key_mask[:, None, :] & (stage if kept is None else stage[:, kept])
        kv = [layer.keys_values(tokens) for layer in self.decoder if isinstance(layer, DecoderLayer)]
        shapes = group_shapes(points, grouping) if cfg.relative_attention or cfg.region_shape else None
        regions = None
        if cfg.region_shape:
            assert shapes is not None
            regions = region_shapes(cfg, shapes, grouping.token_mask)[:, self.slot_stage]
        memory = SceneMemory(tokens, kv, cross, context, valid, slot_regions=regions, canonical=turn)
        if cfg.pose_patch:
            memory = replace(memory, cloud=CloudIndex(points, x.point_mask))
        if cfg.moved_object or moved:  # each stage's o_manipulated tokens: after the whole cloud's, region 2 s
            g = cfg.groups_per_region
            first = cfg.groups_all + 2 * g * torch.arange(cfg.s_max, device=points.device)
            tok = (first[:, None] + torch.arange(g, device=points.device)).flatten()  # (S g,)
            held = x.stage_mask & ~x.is_gripper
            held_tok = grouping.centre[:, tok].reshape(B, cfg.s_max, g)
            found = grouping.token_mask[:, tok].reshape(B, cfg.s_max, g)
            memory = replace(memory, moved=moved_objects(points, x.point_mask, x.manipulated, held, held_tok, found))
        if cfg.relative_attention:
            assert shapes is not None
            centres = torch.gather(points, 1, grouping.centre[..., None].expand(-1, -1, 3))
            if kept is not None:  # the point tokens kept, as the scene tokens are
                point_kept = kept[kept < point_tok.shape[1]]
                centres, shapes = centres[:, point_kept], shapes[:, point_kept]
            memory = replace(memory, point_centres=centres, point_shapes=shapes)
        return memory

    def stage_allowed(self, num_point_tokens: int, num_text_tokens: int) -> torch.Tensor:
        """``(L, T)``: slot of stage ``s`` may see whole-cloud tokens, text tokens and stage ``s``'s regions."""
        cfg = self.cfg
        source = torch.cat(
            (
                torch.full((cfg.groups_all,), -1),
                torch.arange(cfg.num_regions).repeat_interleave(cfg.groups_per_region) // 2,
                torch.full((num_text_tokens,), -1),
            )
        )
        assert len(source) == num_point_tokens + num_text_tokens
        return (source[None, :] == -1) | (source[None, :] == self.slot_stage.cpu()[:, None])

    def region_features(self, memory: SceneMemory, T: torch.Tensor) -> torch.Tensor:
        """``(B, N, L, 12)``: the shapes of each slot's stage's o_manipulated and o_env in the
        pose's own frame, ``R^T C R`` (:func:`shape_entries` of each)."""
        assert memory.slot_regions is not None
        C = memory.slot_regions[:, None]  # (B, 1, L, 2, 3, 3)
        return shape_entries(in_pose_frame(T[..., None, :3, :3], C)).flatten(-2)

    def relative_features(self, memory: SceneMemory, T: torch.Tensor) -> torch.Tensor:
        """``(B, N * L, T_tokens, F)``: every point token seen from every pose's own frame: the
        Fourier encoding of its centre ``R^T (c - t)`` and its group's shape ``R^T C R``
        (:func:`group_shapes`, the entries :data:`SHAPE_ENTRIES`); zeros for the text tokens,
        which have no place.

        The shape is what tells a pose how a symmetric part lies *relative to its own axes*: a
        slot floor patch elongated along the pose's x has a large ``xx`` entry whatever the
        slot's yaw in the world. Averaged by attention over a region it stays that region's
        second moment in the pose frame, which no average of point positions gives."""
        assert memory.point_centres is not None and memory.point_shapes is not None
        B, N, L = T.shape[:3]
        R = T[..., :3, :3]
        offset = memory.point_centres[:, None, None] - T[:, :, :, None, :3, 3]  # (B, N, L, Tp, 3)
        local = torch.einsum("bnlji,bnlpj->bnlpi", R, offset)
        shape = in_pose_frame(R[..., None, :, :], memory.point_shapes[:, None, None])  # (B, N, L, Tp, 3, 3)
        rel = torch.cat((fourier_features(local, self.cfg.fourier_bands), shape_entries(shape)), dim=-1).flatten(1, 2)
        text = memory.tokens.shape[1] - rel.shape[2]
        return torch.cat((rel, rel.new_zeros(B, N * L, text, rel.shape[-1])), dim=2)

    def forward(self, x: PolicyInputs, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Encode and denoise in one call (training; what DDP wraps). Shapes as :meth:`denoise`."""
        return self.denoise(self.encode(x), T, s)

    def denoise(self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``T (B, N, L, 4, 4)``, ``s (B, N)`` -> ``v (B, N, L, 6)``."""
        turn = memory.canonical
        if turn is None:
            return self.denoise_seen(memory, T, s)
        # poses into the scene's frame, R_c^T T; the rotation part of v is in each pose's own frame
        # and stays, the translation part is a world-frame vector and turns back with R_c
        Rc = turn[:, None, None]  # (B, 1, 1, 3, 3)
        v = self.denoise_seen(memory, self.into_seen(memory, T), s)
        return torch.cat(((Rc @ v[..., :3, None])[..., 0], v[..., 3:]), dim=-1)

    def estimate(self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """The clean poses ``T0 (B, N, L, 4, 4)`` the network sees in ``T`` at levels ``s (B, N)``:
        ``T (+) denormalise(denoise(T, s))`` (:func:`comok.policy.diffusion.apply_tangent`), with
        the clean rotation taken as estimated instead of through ``exp(log(R^T R0_hat))``, which
        gives the same rotation up to rounding. What the sampler steps from."""
        return self.estimate_states(memory, T, s)[0]

    def estimate_states(
        self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`estimate` and the pose states ``(B, N, L, width)`` it read them from
        (:meth:`pose_states`), which the ranking head reads at the sampler's last step."""
        T_seen = self.into_seen(memory, T)
        h, f_t, R0 = self.states_and_outputs(memory, T_seen, s)
        sigma_t = self.schedule.sigmas(s)[0][..., None, None].to(T.dtype)
        if memory.canonical is not None:  # back into the world: R_c of the step and of the rotation
            Rc = memory.canonical[:, None, None]
            f_t, R0 = (Rc @ f_t[..., None])[..., 0], Rc @ R0
        T0 = T.clone()
        T0[..., :3, 3] = T[..., :3, 3] + sigma_t * f_t
        T0[..., :3, :3] = R0
        return T0, h

    def into_seen(self, memory: SceneMemory, T: torch.Tensor) -> torch.Tensor:
        """World poses ``T (B, N, L, 4, 4)`` in the frame the network sees the scene in, ``R_c^T T``."""
        if memory.canonical is None:
            return T
        T_c = T.clone()
        T_c[..., :3, :] = memory.canonical[:, None, None].transpose(-1, -2) @ T[..., :3, :]
        return T_c

    def denoise_seen(self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """:meth:`denoise` with poses and vector in the frame the network sees the scene in."""
        return as_vector(T, self.schedule.sigmas(s)[1], *self.outputs(memory, T, s))

    def outputs(self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The network on poses ``T`` seen in the scene's frame: :func:`clean_estimate`'s
        normalised translation step ``(B, N, L, 3)`` and clean rotations ``(B, N, L, 3, 3)``."""
        _, f_t, R0 = self.states_and_outputs(memory, T, s)
        return f_t, R0

    def read_out(self, T: torch.Tensor, s: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`outputs` from the pose states ``h`` of poses ``T`` (seen in the scene's frame)."""
        raw = self.out(h)
        body = None if self.out_body is None else self.out_body(h)
        sigma_r = self.schedule.sigmas(s)[1]
        return clean_estimate(T, sigma_r, raw[..., :3], raw[..., 3:], self.cfg.rotation_sigma_data, body)

    def pose_states(self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """The pose tokens' last states ``(B, N, L, width)`` (normalised) for poses ``T`` seen in
        the scene's frame at levels ``s (B, N)``: what the output heads read."""
        return self.pose_pass(memory, T, s, False)[0]

    def states_and_outputs(
        self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`pose_states` and :meth:`read_out` of them, in one pass."""
        h, f_t, R0 = self.pose_pass(memory, T, s, True)
        assert f_t is not None and R0 is not None
        return h, f_t, R0

    def pose_pass(
        self, memory: SceneMemory, T: torch.Tensor, s: torch.Tensor, read_out: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """:meth:`pose_states` and, with ``read_out``, :meth:`read_out`'s outputs. The look-ups in
        the cloud run here, the network in :meth:`pose_network`, traced where the sampler calls
        it often (:mod:`comok.policy.tracing`)."""
        N = T.shape[1]
        region = None
        if self.region_in is not None:
            region = self.region_features(memory, T)
        points_h = patch_idx = patch_within = None
        if self.patch is not None:
            assert memory.cloud is not None
            points_h = memory.cloud.homogeneous
            patch_idx, patch_within = self.patch.lookup(memory.cloud, T)
        extra = None
        if self.moved is not None:
            assert memory.moved is not None
            extra = self.moved(memory.moved, T, memory.layout_slots())
        cross = memory.cross_allowed
        if cross is not None and cross.shape[1] > 1:  # per-slot stage masks: repeat for every chain
            cross = cross.repeat(1, N, 1)
        self_allowed = None if bool(memory.pose_valid.all()) else memory.pose_valid[:, None, :]
        rel = None if memory.point_centres is None else self.relative_features(memory, T)
        args = (T, s, memory.pose_context, points_h, patch_idx, patch_within, region, extra, self_allowed, cross)
        if rel is None:  # the pair features are not traced
            traced = self.traces.run(self, (*args, *memory.kv), read_out)
            if traced is not None:
                return traced
        h = self.pose_network(*args, *memory.kv, rel=rel)
        return (h, *self.read_out(T, s, h)) if read_out else (h, None, None)

    def pose_network(
        self,
        T: torch.Tensor,
        s: torch.Tensor,
        context: torch.Tensor,
        points_h: torch.Tensor | None,
        patch_idx: torch.Tensor | None,
        patch_within: torch.Tensor | None,
        region: torch.Tensor | None,
        extra: torch.Tensor | None,
        self_allowed: torch.Tensor | None,
        cross_allowed: torch.Tensor | None,
        *kv: torch.Tensor,
        rel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`pose_states` from what it looked up: poses ``T (B, N, L, 4, 4)`` (scene's frame)
        at levels ``s (B, N)``, the slots' context ``(B, L, W)``, the cloud's points as
        :attr:`CloudIndex.homogeneous` and the patches' neighbours in it
        (:meth:`PosePatchEncoder.lookup`), the region features, a term added as it is (the
        moved objects'), the attention masks, each decoder layer's keys and values and the pair
        features; None for what the model does not read."""
        level = torch.log(s) / math.log(self.cfg.s_min)  # 1 at s_min, 0 at s = 1
        h = (
            self.pose_in(pose_features(T))
            + self.level_in(fourier_features(level[..., None], self.cfg.fourier_bands))[:, :, None]
            + context[:, None]
        )
        if self.pose_position is not None:
            h = h + self.pose_position(fourier_features(T[..., :3, 3], self.cfg.fourier_bands))
        if self.region_in is not None and region is not None:
            h = h + self.region_in(region)
        if self.patch is not None and points_h is not None and patch_idx is not None and patch_within is not None:
            h = h + self.patch.project(self.patch.inputs(points_h, patch_idx, patch_within, T))
        if extra is not None:
            h = h + extra
        for layer, layer_kv in zip(self.decoder, kv, strict=True):
            h = layer(h, self_allowed, layer_kv, cross_allowed, rel)
        states: torch.Tensor = self.out_norm(h)
        return states
