"""Junction: a branch roadway off the main line (same cross-section), a stub with a closed end whose
mouth is a real opening in the main roadway's rib.

Built from volumes rather than an exact surface intersection: A is the main roadway's interior (its
ideal cross-section around the nearest centreline point), B the branch's interior (its ideal
cross-section swept along its straight axis from the main centreline to the closed end). Main lining
triangles (ribs and roof, not the floor) and main wire-mesh panels with all three vertices inside B
shrunk by ``MARGIN`` are removed; branch triangles with all three vertices inside A shrunk by
``MARGIN`` are removed. Both kept surfaces then reach ``MARGIN`` past the intersection curve (more than
the rib relief, so the displaced meshes overlap too) and their union is closed: no ray leaves through
the mouth (tests cast dense ray fans there). The main floor is kept whole; the branch floor starts
``MARGIN`` inside the main rib line, and both floors are level (no relief, no ruts) round the mouth, so
they overlap in one plane (a step between two overlapping floors would let grazing rays slip out). The price of the overlap: jagged tabs of up to one triangle
(~0.1-0.25 m) at the edges of the opening, like broken rock round a real mouth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from lvio.datasets.sim import materials as mt
from lvio.datasets.sim.mesh import Part, boxes, concat
from lvio.datasets.sim.presets import Piece, RoadwayConfig
from lvio.datasets.sim.roadway import Centreline
from scipy.spatial import cKDTree

from lvio.errors import ConfigError

MARGIN = 0.08  # m, overlap of the two surfaces past the intersection (> rib relief ~0.06 m)
BRANCH_DS = 0.1  # m between the branch's mesh rings (finer than the main: smaller tabs at the mouth)


@dataclass
class Branch:
    """Where the branch is: axis from ``origin`` (on the main centreline, floor level) along ``direction``."""

    name: str
    s: float  # main chainage of the origin
    origin: np.ndarray  # (3,)
    direction: np.ndarray  # (3,) unit, horizontal
    lateral: np.ndarray  # (3,) unit, horizontal, left of the direction
    length: float  # m from the origin to the closed end
    mouth: tuple[float, float]  # main chainage span of the opening
    centreline: Centreline


def level_near(s0: float, s1: float, ramp: float = 1.0):
    """Floor-relief weight per chainage: 0 within ``ramp`` of [s0, s1], rising (smoothstep) to 1 over ``ramp``."""
    from lvio.datasets.sim.roadway import smoothstep

    def w(s: np.ndarray) -> np.ndarray:
        dist = np.maximum(s0 - s, 0.0) + np.maximum(s - s1, 0.0)
        return smoothstep((dist - ramp) / ramp)

    return w


def inside_section(cfg: RoadwayConfig, y: np.ndarray, z: np.ndarray, margin: float, z_lo: float) -> np.ndarray:
    """Points (lateral y, up z) strictly inside the ideal cross-section shrunk by ``margin`` (z > z_lo)."""
    half = cfg.width / 2 - margin
    if cfg.section == "arch":
        top = cfg.wall_height + np.sqrt(np.maximum(half**2 - y**2, 0.0))
    else:
        top = np.full_like(y, cfg.height - margin)
    return (np.abs(y) < half) & (z > z_lo) & (z < top)


def plan_branch(cfg: RoadwayConfig, cl: Centreline) -> Branch:
    j = cfg.junction
    if not 45.0 <= j.angle_deg <= 135.0:
        raise ConfigError(f"junction angle must be 45-135 deg, got {j.angle_deg}", "roadway.junction.angle_deg")
    half = cfg.width / 2
    alpha = np.radians(j.angle_deg)
    span = (j.s - half / np.sin(alpha) - max(0.0, -half / np.tan(alpha)),
            j.s + half / np.sin(alpha) + max(0.0, half / np.tan(alpha)))
    if span[0] < 2.0 or span[1] > cl.length - 2.0:
        raise ConfigError(f"junction at s={j.s} m does not fit on the {cl.length:.0f} m roadway", "roadway.junction.s")
    if j.length < cfg.width / np.sin(alpha) + 3.0:
        raise ConfigError(f"junction length {j.length} m is too short", "roadway.junction.length", "use >= 8 m")
    z = cl.at(np.linspace(span[0] - 2.0, span[1] + 2.0, 50))[0][:, 2]
    if np.ptp(z) > 1e-3:
        raise ConfigError(f"junction at s={j.s} m is on a slope", "roadway.junction.s", "put it on a level stretch")
    o, tan, lat, _ = cl.at(np.array([j.s]))
    sign = 1.0 if j.side == "left" else -1.0
    d = np.cos(alpha) * tan[0] + sign * np.sin(alpha) * lat[0]
    d[2] = 0.0
    d /= np.linalg.norm(d)
    lb = np.array([-d[1], d[0], 0.0])
    s = np.arange(0.0, j.length + 1e-9, 0.02)
    bcl = Centreline(s, o[0] + s[:, None] * d, np.full(len(s), np.arctan2(d[1], d[0])), np.zeros(len(s)))
    return Branch("junction", float(j.s), o[0], d, lb, float(j.length), (float(span[0]), float(span[1])), bcl)


def branch_parts(cfg: RoadwayConfig, br: Branch, seed: int) -> list[Part]:
    """The branch's lining (closed far end), wire mesh, arch sets with roof bolts and an equipment box."""
    from lvio.datasets.sim.furniture import arch_sets, roof_bolts
    from lvio.datasets.sim.roadway import _lining, mesh_panels

    bcfg = replace(cfg, pieces=[Piece("junction", br.length)], recess_every=0.0, ds=BRANCH_DS)
    edges = np.array([0.0, br.length])
    half = cfg.width / 2
    alpha = np.radians(cfg.junction.angle_deg)
    u_clear = half * (1 + abs(np.cos(alpha))) / np.sin(alpha) + 0.5  # both branch ribs clear of the main
    lining, _, grid = _lining(bcfg, br.centreline, edges, seed + 101, level_near(-1.0, u_clear))
    parts = [lining]
    if cfg.wire_mesh and cfg.section != "corridor":
        parts.append(mesh_panels(bcfg, grid, np.ones(len(grid.s), bool)))
    st = np.arange(u_clear, br.length - 0.4, cfg.support_spacing)
    if len(st) and cfg.section != "corridor":
        parts += arch_sets(bcfg, br.centreline, st, False, 0.12, 0.11)
        parts += roof_bolts(bcfg, br.centreline, st[:-1])
    c, tan, lat, up = br.centreline.at(np.array([br.length - 2.0]))
    y = half - 0.4
    parts.append(boxes(c + y * lat + 0.45 * up, np.stack([tan, lat, up], -1), [0.5, 0.35, 0.45], mt.MAT["box"]))
    parts.append(boxes(c + (y - 0.36) * lat + 0.7 * up, np.stack([tan, lat, up], -1), [0.15, 0.005, 0.1],
                       mt.MAT["reflector"]))
    return parts


def main_local(cl: Centreline, tree: cKDTree, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lateral, up) of world points in the main roadway's cross-section at the nearest centreline point."""
    _, i = tree.query(p[:, :2])
    c = cl.xyz[i]
    psi = cl.heading[i]
    y = -(p[:, 0] - c[:, 0]) * np.sin(psi) + (p[:, 1] - c[:, 1]) * np.cos(psi)
    return y, p[:, 2] - c[:, 2]


def inside_main(cfg: RoadwayConfig, cl: Centreline, p: np.ndarray) -> np.ndarray:
    """Points inside the main roadway (shrunk by MARGIN; its floor counts as inside)."""
    tree = cKDTree(cl.xyz[:, :2])
    y, z = main_local(cl, tree, p)
    return inside_section(cfg, y, z, MARGIN, -0.5)


def inside_branch(cfg: RoadwayConfig, br: Branch, p: np.ndarray) -> np.ndarray:
    """Points inside the branch (shrunk by MARGIN; above its floor level)."""
    q = p - br.origin
    u, v, z = q @ br.direction, q @ br.lateral, q[:, 2]
    return (u > 0.0) & (u < br.length - MARGIN) & inside_section(cfg, v, z, MARGIN, -0.02)


def cut(V: np.ndarray, F: np.ndarray, candidates: np.ndarray, inside) -> np.ndarray:
    """Mask of the ``candidates`` faces with all three vertices inside (``inside(points) -> bool``)."""
    out = np.zeros(len(F), bool)
    idx = np.nonzero(candidates)[0]
    if len(idx):
        verts = np.unique(F[idx])
        ins = np.zeros(len(V), bool)
        ins[verts] = inside(V[verts])
        out[idx] = ins[F[idx]].all(1)
    return out


def build_junction(cfg: RoadwayConfig, cl: Centreline, br: Branch, V: np.ndarray, F: np.ndarray,
                   removable: np.ndarray, seed: int) -> tuple[np.ndarray, Part]:
    """Mark the main faces to remove (``removable``: ribs/roof/mesh faces) and mesh the branch (its faces
    inside the main roadway already removed)."""
    near = np.linalg.norm(V[F[:, 0], :2] - br.origin[:2], axis=1) < br.length + cfg.width
    drop_main = cut(V, F, removable & near, lambda p: inside_branch(cfg, br, p))
    bV, bF, bM = concat(branch_parts(cfg, br, seed))
    drop_b = cut(bV, bF, np.ones(len(bF), bool), lambda p: inside_main(cfg, cl, p))
    return drop_main, (bV, bF[~drop_b], bM[~drop_b])
