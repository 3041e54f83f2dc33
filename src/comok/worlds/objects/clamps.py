"""Procedural cable clamps: a U-shaped block of boxes with a vertical slot open at the top.

Object frame: origin at the centre of the block's bottom face, z up. The slot runs along x
through the whole block; it is open at the top and at both ends. Built from three boxes: a
base under the slot and two jaws on it, one on each side (±y) of the slot::

        jaw   slot   jaw          (section in the y-z plane)
       |###|       |###|  <- slot top, z = base_height + slot_depth
       |###|       |###|
       |###|_______|###|  <- slot bottom, z = base_height
       |###############|
       |#####base######|  z = 0

Parameters [m]:

| name | range | meaning |
|---|---|---|
| slot_width | 0.008 - 0.024 | gap between the jaws (scenes set it to rope diameter x 1.3 - 2.0) |
| slot_depth | 0.02 - 0.04 | jaw height above the slot bottom |
| jaw_length | 0.03 - 0.06 | jaw (and slot) length along x |
| jaw_thickness | 0.010 - 0.018 | jaw thickness along y |
| base_height | 0.006 - 0.014 | base thickness under the slot |

The slot width depends on the rope it is used with, so :func:`make` takes it as an optional
override and :func:`make_clamp` builds a clamp from explicit parameters.

Ground truth:

- ``"slot"``, ``(4, 4)``: origin at the centre of the slot's top opening, z up (a rope is
  inserted top-down, along -z), x along the slot's length.
- ``"slot_set"``, ``(2, 4, 4)``: ``"slot"`` and its rotation by pi about z; a rope patch whose
  frame (x along the rope) reaches either one lies along the slot.

A clamp is a heavy fixture: scenes add it without a free joint
(``asset.add_to(spec.worldbody, name, T_w_clamp, free=False)``), so it is static and never
moved by the rope or the gripper.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from comok.errors import InvalidInputError
from comok.worlds.assets import Geom, ObjectAsset, family_rng, frame_from_axes

FAMILY = "clamp"
NUM_INSTANCES = {"train": 24, "heldout": 2}
PARAM_SPACE: dict[str, tuple[float, float]] = {
    "slot_width": (0.008, 0.024),
    "slot_depth": (0.02, 0.04),
    "jaw_length": (0.03, 0.06),
    "jaw_thickness": (0.010, 0.018),
    "base_height": (0.006, 0.014),
}
RGBA_BASE = (0.35, 0.37, 0.40, 1.0)
RGBA_JAW = (0.55, 0.58, 0.62, 1.0)
MASS = 2.0  # [kg]; irrelevant when static, but keeps the asset valid and a free clamp stable
FRICTION = 0.8


def make(split: str, index: int, *, slot_width: float | None = None) -> ObjectAsset:
    """Clamp ``index`` of ``split``; ``slot_width`` [m] overrides the sampled gap between the jaws."""
    rng = family_rng(FAMILY, split, index)
    p = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PARAM_SPACE.items()}
    if slot_width is not None:
        p["slot_width"] = float(slot_width)
    return make_clamp(**p, split=split, index=index)


def make_clamp(
    slot_width: float,
    slot_depth: float = 0.03,
    jaw_length: float = 0.045,
    jaw_thickness: float = 0.014,
    base_height: float = 0.01,
    *,
    split: str = "train",
    index: int = 0,
) -> ObjectAsset:
    """A clamp with explicit dimensions [m] (see the module docstring for their meaning)."""
    params: Mapping[str, float] = {
        "slot_width": slot_width,
        "slot_depth": slot_depth,
        "jaw_length": jaw_length,
        "jaw_thickness": jaw_thickness,
        "base_height": base_height,
    }
    for key, value in params.items():
        if not (math.isfinite(value) and value > 0):
            raise InvalidInputError(key, f"must be a positive length [m], got {value}")
    total_width = slot_width + 2 * jaw_thickness
    base = Geom(
        "box",
        (jaw_length / 2, total_width / 2, base_height / 2),
        frame_from_axes([0.0, 0.0, base_height / 2], [0, 0, 1]),
        RGBA_BASE,
    )
    jaw_y = slot_width / 2 + jaw_thickness / 2
    jaw_z = base_height + slot_depth / 2
    jaws = tuple(
        Geom(
            "box",
            (jaw_length / 2, jaw_thickness / 2, slot_depth / 2),
            frame_from_axes([0.0, side * jaw_y, jaw_z], [0, 0, 1]),
            RGBA_JAW,
        )
        for side in (-1.0, 1.0)
    )
    T_obj_slot = frame_from_axes([0.0, 0.0, base_height + slot_depth], [0, 0, 1], x_hint=[1, 0, 0])
    T_slot_flipped = np.diag([-1.0, -1.0, 1.0, 1.0])  # rotation by pi about the slot's z
    frames = {"slot": T_obj_slot, "slot_set": np.stack([T_obj_slot, T_obj_slot @ T_slot_flipped])}
    return ObjectAsset(FAMILY, index, split, dict(params), (base, *jaws), MASS, frames, friction=FRICTION)


def slot_dimensions(asset: ObjectAsset) -> tuple[float, float, float]:
    """``(slot_width, slot_depth, slot_length)`` [m] of a clamp asset (the arguments of ``ropes.rope_in_slot``)."""
    p = asset.params
    return float(p["slot_width"]), float(p["slot_depth"]), float(p["jaw_length"])
