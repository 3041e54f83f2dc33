"""Procedural mug racks: a weighted base, a vertical post and one stick angled up from it.

Object frame: origin at the centre of the base's bottom face, z up. The stick leaves the post
towards +x (before the scene rotates the rack about z).

Three kinds (``kind`` parameter): 0 = round post (cylinder), 1 = square post (box),
2 = thin round post with a wider, heavier base. Parameters [m, rad]:

| name | range | meaning |
|---|---|---|
| kind | 0 / 1 / 2 | post shape, above |
| post_height | 0.22 - 0.32 | height of the stick's root on the post |
| post_radius | 0.012 - 0.020 | post radius (half-width for the square post) |
| stick_angle | 0.15 - 0.45 | stick elevation above horizontal [rad] |
| stick_length | 0.09 - 0.14 | stick length from the post surface to the tip |
| stick_radius | 0.005 - 0.008 | stick radius |
| base_half | 0.07 - 0.10 | half-size of the square base |

Ground truth: ``"stick"``, ``(1, 4, 4)``: the stick tip (end of its centre line), z along the
stick pointing out of the post, x in the vertical plane of the stick (pointing up-ish). A point at
``-s`` along z from the tip lies on the stick for ``0 < s < stick_length``.
"""

from __future__ import annotations

import math

import numpy as np

from comok.worlds.assets import Geom, ObjectAsset, family_rng, frame_from_axes

FAMILY = "rack"
NUM_INSTANCES = {"train": 30, "heldout": 3}
PARAM_SPACE: dict[str, tuple[float, float]] = {
    "kind": (0, 2),
    "post_height": (0.22, 0.32),
    "post_radius": (0.012, 0.020),
    "stick_angle": (0.15, 0.45),
    "stick_length": (0.09, 0.14),
    "stick_radius": (0.005, 0.008),
    "base_half": (0.07, 0.10),
}
RGBA = (0.55, 0.38, 0.22, 1.0)
BASE_THICKNESS = 0.02


def make(split: str, index: int) -> ObjectAsset:
    """Rack ``index`` of ``split``; kinds cycle 0, 1, 2 so every split has all three."""
    rng = family_rng(FAMILY, split, index)
    p = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PARAM_SPACE.items() if k != "kind"}
    p["kind"] = float(index % 3)
    kind = int(p["kind"])
    if kind == 2:
        p["post_radius"] = PARAM_SPACE["post_radius"][0]
        p["base_half"] = PARAM_SPACE["base_half"][1]
    top = p["post_height"] + 0.04
    post_z = BASE_THICKNESS + (top - BASE_THICKNESS) / 2
    post_T = frame_from_axes([0, 0, post_z], [0, 0, 1])
    post_half = (top - BASE_THICKNESS) / 2
    post = (
        Geom("box", (p["post_radius"], p["post_radius"], post_half), post_T, RGBA)
        if kind == 1
        else Geom("cylinder", (p["post_radius"], post_half), post_T, RGBA)
    )
    base = Geom(
        "box", (p["base_half"], p["base_half"], BASE_THICKNESS / 2), frame_from_axes([0, 0, 0.01], [0, 0, 1]), RGBA
    )
    direction = np.array([math.cos(p["stick_angle"]), 0.0, math.sin(p["stick_angle"])])
    root = np.array([0.0, 0.0, p["post_height"]])
    tip = root + direction * (p["post_radius"] + p["stick_length"])
    stick_T = frame_from_axes((root + tip) / 2, direction)
    stick = Geom("capsule", (p["stick_radius"], float(np.linalg.norm(tip - root)) / 2), stick_T, RGBA)
    frames = {"stick": frame_from_axes(tip, direction, x_hint=[0, 0, 1])[None]}
    return ObjectAsset(FAMILY, index, split, p, (base, post, stick), 3.0, frames, friction=0.6)
