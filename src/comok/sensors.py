"""Cameras, depth images and point clouds: the sensing types shared by simulation and real robots.

Cameras follow the OpenCV convention: x right, y down, z forward (optical axis); ``T_w_cam`` is
the camera pose in the world. A depth image holds the z-depth [m] of each pixel (0 = no return).
The same back-projection (:func:`points_from_depth`) serves simulated images
(:mod:`comok.worlds.sensing`) and a user's real RGB-D images, so both give the same
:class:`PointCloud` type. Nothing here needs MuJoCo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError
from comok.fileio import atomic_write_bytes
from comok.geometry.checks import require_pose

Pose = NDArray[np.float64]
UNLABELLED = -1


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        T_w_cam: Shape ``(4, 4)``, OpenCV-convention camera pose in the world.
        width, height: Image size [px].
        fovy: Vertical field of view [deg].
    """

    T_w_cam: Pose
    width: int = 96
    height: int = 72
    fovy: float = 50.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_w_cam", require_pose(self.T_w_cam, "camera.T_w_cam"))
        if self.width <= 0 or self.height <= 0:
            raise InvalidInputError("camera", f"image size must be positive, got {self.width}x{self.height}")
        if not 0 < self.fovy < 180:
            raise InvalidInputError("camera.fovy", f"must be in (0, 180) degrees, got {self.fovy}")

    @property
    def K(self) -> NDArray[np.float64]:
        """Intrinsics ``(3, 3)`` [px]: square pixels, principal point at the image centre."""
        f = 0.5 * self.height / math.tan(math.radians(self.fovy) / 2)
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2], [0.0, 0.0, 1.0]])

    @staticmethod
    def look_at(eye: Any, target: Any, width: int = 96, height: int = 72, fovy: float = 50.0) -> Camera:
        """A camera at ``eye`` [m] looking at ``target`` with the image's "up" towards world +z."""
        eye_v, target_v = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
        z = target_v - eye_v
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-6:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = eye_v
        return Camera(T, width, height, fovy)


@dataclass(frozen=True)
class DepthNoise:
    """Depth noise: ``sigma(z) = std + std_quadratic * z^2`` [m] (structured-light-like), plus a
    fraction ``dropout`` of pixels that return nothing. Seeded."""

    std: float = 0.0
    std_quadratic: float = 0.0
    dropout: float = 0.0
    seed: int = 0

    def apply(self, depth: NDArray[np.float64]) -> NDArray[np.float64]:
        """A noisy copy of ``depth`` ``(H, W)``; pixels without return stay 0."""
        rng = np.random.default_rng(self.seed)
        valid = depth > 0
        sigma = self.std + self.std_quadratic * depth**2
        noisy = np.where(valid, depth + sigma * rng.standard_normal(depth.shape), 0.0)
        if self.dropout > 0:
            noisy[rng.random(depth.shape) < self.dropout] = 0.0
        return np.clip(noisy, 0.0, None)


@dataclass(frozen=True)
class PointCloud:
    """A world-frame point cloud with optional colour and per-point instance labels.

    Attributes:
        points: Shape ``(N, 3)`` float32 [m], world frame.
        instance: Shape ``(N,)`` int32, index into ``names`` or -1 for unlabelled.
        names: Instance names (e.g. ``"table"``, ``"mug-heldout-003"``).
        rgb: Shape ``(N, 3)`` uint8 or None.
    """

    points: NDArray[np.float32]
    instance: NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    names: tuple[str, ...] = ()
    rgb: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InvalidInputError("points", f"shape {pts.shape}, expected (N, 3)", "pass an (N, 3) array in metres")
        if not np.all(np.isfinite(pts)):
            raise InvalidInputError(
                "points", "contains NaN or inf", "drop invalid depth returns before building a cloud"
            )
        inst = np.asarray(self.instance, dtype=np.int32)
        if inst.size == 0:
            inst = np.full(len(pts), UNLABELLED, np.int32)
        if inst.shape != (len(pts),):
            raise InvalidInputError("instance", f"shape {inst.shape}, expected ({len(pts)},)")
        if inst.size and (inst.max(initial=-1) >= len(self.names) or inst.min(initial=0) < UNLABELLED):
            raise InvalidInputError("instance", "labels must be -1 or index into names")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "instance", inst)
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != pts.shape:
                raise InvalidInputError("rgb", f"shape {rgb.shape}, expected {pts.shape}")
            object.__setattr__(self, "rgb", rgb.astype(np.uint8))

    def __len__(self) -> int:
        return len(self.points)

    def mask(self, name: str) -> NDArray[np.bool_]:
        """Boolean mask ``(N,)`` of the points of instance ``name``."""
        if name not in self.names:
            raise InvalidInputError("name", f"no instance {name!r}", f"instances: {list(self.names)}")
        selected: NDArray[np.bool_] = self.instance == self.names.index(name)
        return selected

    def concat(self, other: PointCloud) -> PointCloud:
        """Both clouds in one, labels merged by name."""
        names = list(self.names) + [n for n in other.names if n not in self.names]
        remap = np.array([names.index(n) for n in other.names] + [UNLABELLED], np.int32)
        other_inst = remap[other.instance]  # -1 indexes the trailing UNLABELLED entry
        rgb = None
        if self.rgb is not None and other.rgb is not None:
            rgb = np.concatenate([self.rgb, other.rgb])
        return PointCloud(
            np.concatenate([self.points, other.points]), np.concatenate([self.instance, other_inst]), tuple(names), rgb
        )

    def select(self, keep: NDArray[np.bool_]) -> PointCloud:
        """The points where ``keep`` ``(N,)`` is true (names unchanged)."""
        rgb = None if self.rgb is None else self.rgb[keep]
        return PointCloud(self.points[keep], self.instance[keep], self.names, rgb)

    def without_robot(self) -> PointCloud:
        """The cloud without the robot's own points: the instances named ``gripper*`` and ``base``
        (the arm), as the simulated worlds label them."""
        robot = [i for i, n in enumerate(self.names) if n.startswith("gripper") or n == "base"]
        return self.select(~np.isin(self.instance, robot))

    def crop(self, x: tuple[float, float], y: tuple[float, float], z: tuple[float, float]) -> PointCloud:
        """The points inside the axis-aligned box ``x`` x ``y`` x ``z`` (each ``(min, max)`` [m])."""
        p = self.points
        keep = np.ones(len(p), dtype=bool)
        for axis, (lo, hi) in enumerate((x, y, z)):
            keep &= (p[:, axis] >= lo) & (p[:, axis] <= hi)
        return self.select(keep)

    def compact(self) -> PointCloud:
        """The same cloud with only the names that label at least one point (indices remapped)."""
        used = sorted(set(self.instance[self.instance >= 0].tolist()))
        remap = np.full(len(self.names) + 1, UNLABELLED, np.int32)
        remap[used] = np.arange(len(used), dtype=np.int32)
        return PointCloud(self.points, remap[self.instance], tuple(self.names[i] for i in used), self.rgb)

    def save_npz(self, path: str | Path) -> Path:
        """Write ``points`` (and ``rgb``, ``instance``, ``names``) as ``.npz`` atomically."""
        import io

        buf = io.BytesIO()
        arrays: dict[str, Any] = {"points": self.points, "instance": self.instance, "names": np.array(self.names)}
        if self.rgb is not None:
            arrays["rgb"] = self.rgb
        np.savez_compressed(buf, **arrays)
        return atomic_write_bytes(path, buf.getvalue())


def load_point_cloud(path: str | Path) -> PointCloud:
    """Read a :class:`PointCloud` from ``.npz`` (``points`` (N, 3), optional ``rgb`` (N, 3) uint8,
    ``instance`` and ``names``); every problem is a :class:`InvalidInputError` naming the file."""
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise InvalidInputError(str(p), "file does not exist", "check the path")
    try:
        with np.load(p, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise InvalidInputError(str(p), f"not a readable .npz file ({err})", "write it with numpy.savez") from None
    if "points" not in arrays:
        found = sorted(arrays)
        raise InvalidInputError(str(p), f"no 'points' array (found {found})", "save the cloud as points=(N, 3)")
    if len(arrays["points"]) == 0:
        raise InvalidInputError(str(p), "the point cloud is empty", "capture a scene with visible geometry")
    names = tuple(str(n) for n in arrays.get("names", np.array([], dtype=str)))
    return PointCloud(arrays["points"], arrays.get("instance", np.zeros(0, np.int32)), names, arrays.get("rgb"))


def pixel_rays(camera: Camera) -> NDArray[np.float64]:
    """Unit-z ray directions ``(H, W, 3)`` in the camera frame, ``K^-1 [u, v, 1]``."""
    K = camera.K
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def points_from_depth(
    depth: Any,
    K: Any,
    T_w_cam: Any,
    rgb: Any = None,
    labels: Any = None,
    names: tuple[str, ...] = (),
    depth_scale: float = 1.0,
    min_depth: float = 0.05,
    max_depth: float = 5.0,
) -> PointCloud:
    """Back-project a depth image into a world-frame :class:`PointCloud`.

    Args:
        depth: Shape ``(H, W)``, z-depth in units of ``depth_scale`` metres (e.g. 0.001 for a
            sensor that reports millimetres); 0 or non-finite = no return.
        K: Intrinsics ``(3, 3)`` [px] (OpenCV convention).
        T_w_cam: Shape ``(4, 4)``, OpenCV-convention camera pose in the world.
        rgb: Optional ``(H, W, 3)`` uint8 image registered to ``depth``.
        labels: Optional ``(H, W)`` int instance labels (index into ``names``, -1 = none).
    """
    d = np.asarray(depth, dtype=np.float64) * depth_scale
    if d.ndim != 2:
        raise InvalidInputError("depth", f"shape {d.shape}, expected (H, W)", "pass a single-channel depth image")
    K_arr = np.asarray(K, dtype=np.float64)
    if K_arr.shape != (3, 3) or K_arr[0, 0] <= 0 or K_arr[1, 1] <= 0:
        raise InvalidInputError("K", "must be a (3, 3) intrinsics matrix with positive focal lengths")
    T = require_pose(T_w_cam, "T_w_cam")
    valid = np.isfinite(d) & (d >= min_depth) & (d <= max_depth)
    if not valid.any():
        raise InvalidInputError(
            "depth", "no pixel has a valid depth", f"check depth_scale (valid range {min_depth}-{max_depth} m)"
        )
    v, u = np.nonzero(valid)
    z = d[v, u]
    pts_cam = np.stack([(u - K_arr[0, 2]) / K_arr[0, 0] * z, (v - K_arr[1, 2]) / K_arr[1, 1] * z, z], axis=1)
    pts_w = pts_cam @ T[:3, :3].T + T[:3, 3]
    inst = np.asarray(labels)[v, u] if labels is not None else np.full(len(z), UNLABELLED)
    colour = np.asarray(rgb)[v, u] if rgb is not None else None
    return PointCloud(pts_w.astype(np.float32), inst.astype(np.int32), tuple(names), colour)
