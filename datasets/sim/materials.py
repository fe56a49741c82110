"""Surface materials: linear RGB albedo, texture contrast, emission.

Texture is per-triangle albedo variation (the mesh faces are 0.1-0.25 m patches), which gives the
camera trackable corners and the LiDAR an intensity pattern at no per-pixel cost. Albedo values are
order-of-magnitude diffuse reflectances chosen by us (not measured): coal ~0.05 (one of the darkest
natural surfaces), rock 0.15-0.3, shotcrete 0.3-0.4, rusty steel 0.2-0.3, yellow paint ~0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    name: str
    rgb: tuple[float, float, float]  # linear albedo
    contrast: float  # relative std of the per-triangle albedo jitter
    emission: float = 0.0  # radiance of a lamp surface (same units as shading)
    retro: bool = False  # retro-reflective (LiDAR intensity > 100)


MATERIALS: list[Material] = [
    Material("coal", (0.055, 0.052, 0.048), 0.45),
    Material("rock", (0.20, 0.18, 0.15), 0.35),
    Material("shotcrete", (0.34, 0.34, 0.33), 0.06),
    Material("steel", (0.13, 0.10, 0.08), 0.25),
    Material("roof_mesh", (0.16, 0.15, 0.14), 0.55),
    Material("floor", (0.07, 0.065, 0.06), 0.35),
    Material("concrete", (0.30, 0.30, 0.29), 0.05),
    Material("box", (0.55, 0.42, 0.05), 0.15),
    Material("duct", (0.55, 0.50, 0.10), 0.08),
    Material("belt", (0.03, 0.03, 0.03), 0.2),
    Material("cable", (0.04, 0.04, 0.05), 0.1),
    Material("wall_paint", (0.62, 0.62, 0.58), 0.12),
    Material("door", (0.25, 0.30, 0.38), 0.12),
    Material("lamp", (0.9, 0.9, 0.85), 0.0, emission=1500.0),
    Material("reflector", (0.7, 0.7, 0.2), 0.05, retro=True),
    Material("end_wall", (0.05, 0.05, 0.05), 0.4),
    Material("wire_mesh", (0.16, 0.15, 0.14), 0.55),  # welded steel mesh panels (texture as roof_mesh)
]
MAT = {m.name: i for i, m in enumerate(MATERIALS)}


def triangle_albedo(mat_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(F, 3) linear RGB albedo per triangle: material colour times a log-normal jitter."""
    base = np.array([m.rgb for m in MATERIALS])[mat_ids]
    contrast = np.array([m.contrast for m in MATERIALS])[mat_ids]
    jitter = np.exp(contrast * rng.standard_normal(len(mat_ids)) - 0.5 * contrast**2)
    return np.clip(base * jitter[:, None], 0.005, 0.95).astype(np.float32)


def emission(mat_ids: np.ndarray) -> np.ndarray:
    return np.array([m.emission for m in MATERIALS], dtype=np.float32)[mat_ids]


def wire_mesh(mat_ids: np.ndarray) -> np.ndarray:
    return np.asarray(mat_ids) == MAT["wire_mesh"]


def retro(mat_ids: np.ndarray) -> np.ndarray:
    return np.array([m.retro for m in MATERIALS])[mat_ids]
