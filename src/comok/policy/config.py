"""The network's configuration: one typed dataclass, validated on construction, saved as JSON beside
the weights (``config.json`` of a checkpoint)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from comok.errors import InvalidInputError

TEXT_DIM = 384
"""Width of the frozen sentence embeddings (all-MiniLM-L6-v2)."""

PATCH_ENCODERS = ("moments", "pointnet")
"""Valid ``PolicyConfig.patch_encoder`` values (:mod:`comok.policy.patches`)."""

CANONICAL_FRAMES = ("axis", "faces")
"""Valid ``PolicyConfig.canonical_frame`` values (:func:`comok.policy.model.scene_turn`)."""


@dataclass(frozen=True)
class PolicyConfig:
    """Sizes of the policy network (:class:`comok.policy.model.ComokPolicy`).

    Attributes:
        width: Token width; heads: attention heads (must divide ``width``).
        encoder_layers: Self-attention layers over point and text tokens (run once per scene).
        decoder_layers: Pose-token layers (self-attention, cross-attention, MLP), run at every
            sampling step.
        groups_all: Point tokens from farthest-point sampling over the whole cloud.
        groups_per_region: Point tokens from each stage region (o_manipulated, o_env of every stage):
            so a small object gets as many tokens as a large one.
        group_size: Neighbours per point token (kNN within the token's region).
        group_scale: Local offsets are divided by this [normalised units] before the PointNet.
        s_max, k_max: Most stages per chain and frames per stage (the pose-token layout is
            ``s_max x (1 + k_max)``: the affordance, then the frames).
        fourier_bands: Frequencies of the positional encoding of token centres and noise levels.
        s_min: Smallest noise level (:class:`comok.policy.diffusion.NoiseSchedule`).
        stage_attention_mask: Pose tokens of stage ``s`` attend only to the whole-cloud tokens, the
            text tokens and stage ``s``'s own region tokens (off: every token; the region tokens
            are told apart by a learned region embedding either way).
        text_dim: Width of the sentence embeddings.
        rotation_sigma_data: Spread [rad] of the clean rotations in the rotation preconditioning
            (:func:`comok.policy.model.clean_estimate`).
        pose_fourier: Pose tokens also get the Fourier encoding of their translation (the one the
            point tokens' centres get), so that attention can compare a pose's position with the
            points' at the encoding's resolution (~1 cm wavelength at 8 bands). Its projection
            starts at zero: a model trained without it can start a run with it
            (:data:`EXTENSIONS`), computing the same function at the first step.
        rotation_power: The rotation noise of level ``s`` is ``pi s^rotation_power``
            (:class:`comok.policy.diffusion.NoiseSchedule`; the translation's stays ``s``). Below 1
            the rotation is still noisy where the translation is already close: a yaw with
            several answers (a slot and its reverse) is then decided with the pose near its place.
            A fine-tune may change it (:data:`EXTENSIONS`); the sampler follows the model's.
        relative_attention: The decoder's cross-attention also sees where each point token lies
            *in the pose's own frame* (the Fourier encoding of ``R^T (c - t)``), in its logits and
            in what it reads out. A pose can then ask "is the slot floor straight ahead of me, or
            a jaw?", which an axis of symmetry needs (a slot reads the same from both ends, so the
            average position of its points says nothing of its direction). Its projections start
            at zero: a warm start may switch it on (:data:`EXTENSIONS`), computing the same
            function at the first step.
        region_shape: Each pose token also gets the shape of its stage's two regions
            (o_manipulated, o_env) seen from its own frame: ``R^T C R`` of the region's mean
            group covariance ``C`` (:func:`comok.policy.pointcloud.group_shapes`). The mean is a
            region's second moment: it names a clamp's slot axis (a linear read-out gives it to
            4 - 5 deg on held-out clamps) where the point positions cannot, and in the pose's
            frame it says directly how far the pose is turned from it. Zero start, like
            ``pose_fourier`` (:data:`EXTENSIONS`).
        canonical_yaw: The network sees each scene turned about the vertical so that the last
            stage's o_env lies along x: the principal horizontal axis of its mean patch shape
            (:func:`comok.policy.model.scene_turn`; a clamp's slot axis to 2.4 deg median on
            held-out clamps, where the shipped network read none of it). Poses go in and the
            denoising vector comes out in the world frame; the turn is inside the model, so the
            network becomes exactly invariant to turning the scene (up to the half turn that an
            axis leaves open). A warm start may switch it on (:data:`EXTENSIONS`): a network
            trained with ``rotate_z`` augmentation has seen every turn of a scene already.
        canonical_frame: Which frame ``canonical_yaw`` turns a scene into: ``"axis"``, the
            principal horizontal axis (:func:`comok.policy.pointcloud.canonical_yaw`), or
            ``"faces"``, that axis turned onto the region's faces where they stand square to
            each other, as a box's or a clamp's do
            (:func:`comok.policy.pointcloud.canonical_faces_yaw`), which lines a box's grasps
            and a clamp's slot up with the frame's axes in scenes where the axis alone misses
            them. A warm start may change it (:data:`EXTENSIONS`).
        pose_patch: Each pose token also reads the raw cloud points next to it: the
            ``patch_points`` points nearest to each of four anchors in the pose's frame (its
            origin, ``patch_offset`` along ``+y`` and ``-y``, where a gripper's pads are, and along
            ``-z``, where its palm is), within ``patch_offset`` of their anchor, in the pose's frame
            and encoded (:mod:`comok.policy.patches`). Zero start, like ``pose_fourier``
            (:data:`EXTENSIONS`).
        patch_encoder: How ``pose_patch`` encodes an anchor's points: ``"moments"`` (the nearest
            point, the share in reach, their mean and second moment; cheap) or ``"pointnet"``.
        patch_points: Points per anchor of ``pose_patch``.
        patch_offset: Anchor spacing and reach of ``pose_patch`` [normalised units].
        pose_body: The network's output also gets a step in each noisy pose's own frame, the
            ``body`` term of :func:`comok.policy.model.clean_estimate` (a translation ``R_s u`` and
            a turn about the pose's own axes), beside the world-frame one. What ``pose_patch``
            reads is in that frame ("the rim wall lies 2 cm along my closing axis"), and so is
            the step it implies; the world-frame output needs it multiplied by the pose's
            rotation first, which a rim grasp's place on its ring, coupled to its turn, asks
            for at every turn. On with ``relative_attention`` and ``region_shape`` anyway. Zero
            start (:data:`EXTENSIONS`).
        moved_object: Each action frame of a held-object stage also reads what lies around its
            object as that frame moves it (``T_k inv(T_affordance)`` applied to the object's
            token centres): the nearest point of the rest of the cloud to each, within
            ``moved_radius`` (:mod:`comok.policy.moved`). A placement into an obstacle or into
            the table shows there, and nowhere near the place frame. Zero start
            (:data:`EXTENSIONS`).
        moved_radius: Reach of ``moved_object``'s nearest-point look-up [normalised units].
    """

    width: int = 128
    heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 4
    mlp_ratio: int = 2
    groups_all: int = 48
    groups_per_region: int = 16
    group_size: int = 24
    group_scale: float = 0.05
    s_max: int = 3
    k_max: int = 3
    fourier_bands: int = 8
    s_min: float = 2e-3
    stage_attention_mask: bool = False
    text_dim: int = TEXT_DIM
    rotation_sigma_data: float = 1.0
    pose_fourier: bool = False
    rotation_power: float = 1.0
    relative_attention: bool = False
    region_shape: bool = False
    canonical_yaw: bool = False
    canonical_frame: str = "axis"
    pose_patch: bool = False
    patch_encoder: str = "moments"
    patch_points: int = 8
    patch_offset: float = 0.07
    pose_body: bool = False
    moved_object: bool = False
    moved_radius: float = 0.07

    def __post_init__(self) -> None:
        positive = (
            "width",
            "heads",
            "encoder_layers",
            "decoder_layers",
            "mlp_ratio",
            "groups_all",
            "groups_per_region",
            "group_size",
            "s_max",
            "k_max",
            "fourier_bands",
            "text_dim",
            "patch_points",
        )
        for key in positive:
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"policy.{key}", f"must be an integer >= 1, got {value!r}")
        if self.width % self.heads:
            raise InvalidInputError("policy.heads", f"{self.heads} does not divide width {self.width}")
        if not (math.isfinite(self.group_scale) and self.group_scale > 0):
            raise InvalidInputError("policy.group_scale", f"must be > 0, got {self.group_scale!r}")
        if not (math.isfinite(self.rotation_sigma_data) and self.rotation_sigma_data > 0):
            raise InvalidInputError(
                "policy.rotation_sigma_data", f"must be > 0 [rad], got {self.rotation_sigma_data!r}"
            )
        if not (isinstance(self.rotation_power, int | float) and 0 < self.rotation_power <= 1):
            raise InvalidInputError("policy.rotation_power", f"must be in (0, 1], got {self.rotation_power!r}")
        for key in ("patch_offset", "moved_radius"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InvalidInputError(f"policy.{key}", f"must be > 0 [normalised units], got {value!r}")
        if self.patch_encoder not in PATCH_ENCODERS:
            raise InvalidInputError(
                "policy.patch_encoder", f"unknown encoder {self.patch_encoder!r}", f"valid: {list(PATCH_ENCODERS)}"
            )
        if self.canonical_frame not in CANONICAL_FRAMES:
            raise InvalidInputError(
                "policy.canonical_frame",
                f"unknown frame {self.canonical_frame!r}",
                f"valid: {list(CANONICAL_FRAMES)}",
            )
        if not 0 < self.s_min < 1:
            raise InvalidInputError("policy.s_min", f"must be in (0, 1), got {self.s_min!r}")

    def extended(self, other: PolicyConfig) -> PolicyConfig:
        """This config with ``other``'s :data:`EXTENSIONS` (what a warm start may add)."""
        return dataclasses.replace(self, **{k: getattr(other, k) for k in EXTENSIONS})

    @property
    def num_regions(self) -> int:
        """Region slots: o_manipulated and o_env of each stage."""
        return 2 * self.s_max

    @property
    def num_pose_tokens(self) -> int:
        return self.s_max * (1 + self.k_max)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Build from JSON; unknown keys are an error naming the valid ones."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InvalidInputError("policy config", f"unknown keys {unknown}", f"valid keys: {sorted(names)}")
        return cls(**data)


EXTENSIONS: tuple[str, ...] = (
    "pose_fourier",
    "rotation_power",
    "relative_attention",
    "region_shape",
    "canonical_yaw",
    "canonical_frame",
    "pose_patch",
    "patch_encoder",
    "patch_points",
    "patch_offset",
    "pose_body",
    "moved_object",
    "moved_radius",
)
"""What a warm start may change: options whose parameters start at zero, so that weights trained
without them still load (the new parameters keep their zero initialisation) and compute the same
function (``pose_fourier``, ``relative_attention``, ``region_shape``, ``pose_patch`` with its encoder
and sizes, ``pose_body``, ``moved_object`` with its reach); the noise schedule's
``rotation_power``; and ``canonical_yaw`` with ``canonical_frame``, the frame the network sees a scene in. A fine-tune
retrains the network for the last two."""
