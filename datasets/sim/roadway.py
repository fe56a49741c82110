"""The roadway scene: centreline, cross-section, lining, mine furniture, lamps, dust, segments.

World frame: z up, the roadway starts at the origin heading +x. The centreline is laid out over a
horizontal chainage ``s``: curvature and grade of each :class:`~.presets.Piece` are blended over
``blend`` metres with a quintic smoothstep, so heading and slope are C2 in ``s``; ``xyz(s)`` is the
integral of (cos psi, sin psi, tan grade). The cross-section lives in the (lateral, up) plane,
lateral = (-sin psi, cos psi, 0) pointing left.

Wire mesh (:func:`mesh_panels`): in supported, non-smooth pieces a thin open surface ``mesh_gap``
(2 cm) inside the roof and the upper ribs (an offset copy of the lining grid, so it follows the
relief), held by the bolt plates; the LiDAR passes a fixed fraction of its rays through it (see
lidar.py), the camera sees it (same texture statistics as the roof_mesh lining it covers).
Junction (optional, ``roadway.junction``): a branch stub off the main line, see junction.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from lvio.datasets.sim import materials as mt
from lvio.datasets.sim.mesh import Part, concat, grid_faces
from lvio.datasets.sim.presets import Piece, RoadwayConfig

from lvio.errors import ConfigError

FLOOR, WALL, ROOF = 0, 1, 2


def smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep 6u^5 - 15u^4 + 10u^3 on [0, 1] (C2 at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def piece_weights(s: np.ndarray, edges: np.ndarray, blend: float) -> np.ndarray:
    """(len(s), P) smoothed indicators of each piece (rows sum to 1 inside the roadway)."""
    step = smoothstep((s[:, None] - edges[None, :] + blend / 2) / blend)  # (N, P+1)
    w = step[:, :-1] - step[:, 1:]
    w[:, 0] += 1.0 - step[:, 0]  # extend the first piece before s = 0
    w[:, -1] += step[:, -1]  # and the last one beyond the end
    return w


@dataclass
class Centreline:
    """Dense samples of the roadway axis (floor level at the centre)."""

    s: np.ndarray  # (K,) chainage, m
    xyz: np.ndarray  # (K, 3)
    heading: np.ndarray  # (K,) rad
    grade: np.ndarray  # (K,) rad

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(xyz, tangent, lateral, up) at chainages ``s`` (linear interpolation of the dense samples)."""
        s = np.atleast_1d(np.asarray(s, float))
        xyz = np.stack([np.interp(s, self.s, self.xyz[:, i]) for i in range(3)], -1)
        psi = np.interp(s, self.s, self.heading)
        c, sn = np.cos(psi), np.sin(psi)
        tangent = np.stack([c, sn, np.zeros_like(c)], -1)
        lateral = np.stack([-sn, c, np.zeros_like(c)], -1)
        up = np.tile([0.0, 0.0, 1.0], (len(s), 1))
        return xyz, tangent, lateral, up


def build_centreline(pieces: list[Piece], ds: float = 0.02) -> Centreline:
    lengths = np.array([p.length for p in pieces], float)
    if np.any(lengths <= 0):
        raise ConfigError("every roadway piece needs a positive length", "roadway.pieces")
    edges = np.concatenate([[0.0], np.cumsum(lengths)])
    blend = float(min(6.0, 0.5 * lengths.min()))
    s = np.arange(0.0, edges[-1] + ds / 2, ds)
    w = piece_weights(s, edges, blend)
    kappa = w @ (np.radians([p.turn_deg for p in pieces]) / lengths)
    grade = w @ np.radians([p.grade_deg for p in pieces])
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    d = np.stack([np.cos(psi), np.sin(psi), np.tan(grade)], -1)
    xyz = np.vstack([[0.0, 0.0, 0.0], np.cumsum(0.5 * (d[1:] + d[:-1]) * ds, axis=0)])
    return Centreline(s, xyz, psi, grade)


def section_profile(cfg: RoadwayConfig) -> tuple[np.ndarray, np.ndarray]:
    """Closed cross-section polygon (M, 2) of (lateral, up) and the part label of each vertex.

    Order: floor left -> right, right wall up, roof (or arch) right -> left, left wall down.
    """
    W, H, st = cfg.width, cfg.height, cfg.profile_step
    half = W / 2

    def line(a, b, part):
        n = max(2, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / st)))
        u = np.linspace(0, 1, n, endpoint=False)[:, None]
        return (1 - u) * np.asarray(a) + u * np.asarray(b), np.full(n, part)

    floor = line((-half, 0.0), (half, 0.0), FLOOR)
    if cfg.section == "arch":
        hw = cfg.wall_height
        wall_r = line((half, 0.0), (half, hw), WALL)
        n = max(8, int(np.ceil(np.pi * half / st)))
        a = np.linspace(0, np.pi, n, endpoint=False)
        roof = (np.stack([half * np.cos(a), hw + half * np.sin(a)], -1), np.full(n, ROOF))
        wall_l = line((-half, hw), (-half, 0.0), WALL)
    else:
        wall_r = line((half, 0.0), (half, H), WALL)
        roof = line((half, H), (-half, H), ROOF)
        wall_l = line((-half, H), (-half, 0.0), WALL)
    parts = [floor, wall_r, roof, wall_l]
    return np.vstack([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def profile_normals(prof: np.ndarray) -> np.ndarray:
    """Inward unit normals of a closed counter-clockwise profile (lateral, up)."""
    t = np.roll(prof, -1, axis=0) - np.roll(prof, 1, axis=0)
    n = np.stack([-t[:, 1], t[:, 0]], -1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def value_noise(x: np.ndarray, y: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth 2-D value noise in [-1, 1] (hashed lattice, quintic interpolation)."""
    gx, gy = x / cell, y / cell
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    fx, fy = smoothstep(gx - ix), smoothstep(gy - iy)

    def h(i, j):
        v = (i * 73856093) ^ (j * 19349663) ^ (seed * 83492791 + 0x9E3779B9)
        v = (v ^ (v >> 13)) * 1274126177
        return ((v ^ (v >> 16)) & 0xFFFF) / 32767.5 - 1.0

    a, b, c, d = h(ix, iy), h(ix + 1, iy), h(ix, iy + 1), h(ix + 1, iy + 1)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


@dataclass
class Segment:
    """A named stretch of the roadway: ``kind`` is e.g. 'smooth', 'dark', 'dust', 'stop', 'curve'."""

    name: str
    kind: str
    s0: float
    s1: float


@dataclass
class Lamp:
    position: np.ndarray  # (3,) world
    power: float  # radiant intensity


@dataclass
class DustCloud:
    centre: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) columns: ellipsoid axes (unit)
    radii: np.ndarray  # (3,) m
    extinction: float  # 1/m (Beer-Lambert)


@dataclass
class Scene:
    """The triangle mesh with per-triangle material and albedo, plus lights, dust and segments."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (F, 3) int32
    material: np.ndarray  # (F,) int16
    albedo: np.ndarray  # (F, 3) float32 linear RGB
    centreline: Centreline
    config: RoadwayConfig
    segments: list[Segment] = field(default_factory=list)
    lamps: list[Lamp] = field(default_factory=list)
    dust: list[DustCloud] = field(default_factory=list)
    piece_edges: np.ndarray = field(default_factory=lambda: np.zeros(1))
    branches: list = field(default_factory=list)  # junction.Branch: side roadways off the main line
    _raycaster: object = None

    @property
    def raycaster(self):
        """open3d ``RaycastingScene`` over the mesh (built once)."""
        if self._raycaster is None:
            from lvio._open3d import o3d

            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._raycaster = rc
        return self._raycaster

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray cast: (t_hit (N,) with inf on miss, triangle id (N,) -1 on miss, unit normals (N, 3))."""
        from lvio._open3d import o3d

        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins  # (N, 3) or one (3,) origin for all rays
        rays[:, 3:] = dirs
        ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return t, prim, ans["primitive_normals"].numpy()

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of (N, 3) world points to the mesh."""
        from lvio._open3d import o3d

        return self.raycaster.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

    def legacy_mesh(self):
        """open3d legacy TriangleMesh with vertex colours (sRGB of the mean albedo) for .ply output."""
        from lvio._open3d import o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
                                      o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        col = np.zeros((len(self.vertices), 3))
        cnt = np.zeros(len(self.vertices))
        for k in range(3):
            np.add.at(col, self.triangles[:, k], self.albedo)
            np.add.at(cnt, self.triangles[:, k], 1)
        col = (col / np.maximum(cnt, 1)[:, None]) ** (1 / 2.2)
        m.vertex_colors = o3d.utility.Vector3dVector(np.clip(col, 0, 1))
        m.compute_triangle_normals()
        return m

    def piece_at(self, s: np.ndarray) -> np.ndarray:
        """Index of the piece containing each chainage."""
        return np.clip(np.searchsorted(self.piece_edges, s, side="right") - 1, 0, len(self.config.pieces) - 1)

    def segments_of(self, kind: str) -> list[Segment]:
        return [g for g in self.segments if g.kind == kind]


def piece_flags(cfg: RoadwayConfig, s: np.ndarray, edges: np.ndarray, attr: str) -> np.ndarray:
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(cfg.pieces) - 1)
    return np.array([bool(getattr(p, attr)) for p in cfg.pieces])[idx]


@dataclass
class LiningGrid:
    """The lining's vertex grid before meshing: rings at chainages ``s`` x profile vertices."""

    s: np.ndarray  # (k,)
    V: np.ndarray  # (k, m, 3) world vertices
    N: np.ndarray  # (k, m, 3) inward unit normals of the ideal profile (world)
    part: np.ndarray  # (m,) FLOOR / WALL / ROOF
    prof: np.ndarray  # (m, 2) ideal profile (lateral, up)


def _lining(cfg: RoadwayConfig, cl: Centreline, edges: np.ndarray, seed: int,
            floor_flat=None) -> tuple[Part, np.ndarray, LiningGrid]:
    """Lining mesh, the part label of each face (FLOOR/WALL/ROOF; -1 on the end walls) and its grid.

    ``floor_flat(s) -> (k,)`` weights scale the floor's relief and ruts ring by ring (0: a level floor,
    used where a junction's floors overlap)."""
    prof, part = section_profile(cfg)
    nrm = profile_normals(prof)
    s = np.arange(0.0, cl.length + 1e-9, cfg.ds)
    if s[-1] < cl.length - 1e-6:
        s = np.append(s, cl.length)
    xyz, _, lat, up = cl.at(s)
    blend = 2.0
    smooth_w = piece_weights(s, edges, blend) @ np.array([float(p.smooth) for p in cfg.pieces])
    rough = 1.0 - smooth_w
    # Arc length around the profile (for the relief noise), and per-vertex displacement along the normal.
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(prof, axis=0), axis=1))])
    S, A = np.meshgrid(s, arc, indexing="ij")
    relief = value_noise(S, A, 0.9, seed) + 0.5 * value_noise(S, A, 0.35, seed + 1)
    disp = np.where(part[None] == FLOOR, cfg.floor_bumps, cfg.rib_roughness) * relief * rough[:, None]
    y = prof[None, :, 0]
    on_floor = part[None] == FLOOR
    ruts = sum(np.exp(-(((y - c) / 0.18) ** 2)) for c in (-1.05, 0.05))  # wheel tracks, 1.1 m gauge
    disp = disp - np.where(on_floor, cfg.rut_depth * ruts, 0.0)
    if floor_flat is not None:
        disp = np.where(prof[None, :, 1] == 0.0, disp * floor_flat(s)[:, None], disp)
    if cfg.recess_every > 0:  # wall recesses (niches) midway between doors, alternating sides
        centres = np.arange(cfg.recess_every / 2, cl.length - 2.0, cfg.recess_every)
        if len(centres):
            j = np.argmin(np.abs(s[:, None] - centres[None]), axis=1)
            side = np.where(j % 2 == 0, -1.0, 1.0)[:, None]
            inside = (np.abs(s - centres[j]) <= cfg.recess_width / 2)[:, None]
            wall = (part[None] == WALL) & (prof[None, :, 1] <= cfg.recess_height) & (np.sign(y) == side)
            disp = disp - cfg.recess_depth * (inside & wall)
    k, m = len(s), len(prof)
    py = prof[None, :, 0] + disp * nrm[None, :, 0]
    pz = prof[None, :, 1] + disp * nrm[None, :, 1]
    V = xyz[:, None, :] + py[..., None] * lat[:, None, :] + pz[..., None] * up[:, None, :]
    grid = LiningGrid(s, V, nrm[None, :, 0, None] * lat[:, None, :] + nrm[None, :, 1, None] * up[:, None, :], part, prof)
    V = V.reshape(-1, 3)
    F = grid_faces(k, m, closed=True)
    # Material of each face from its ring's piece and its profile vertex's part.
    ring = F[:, 0] // m
    pv = F[:, 0] % m
    smooth = piece_flags(cfg, s[ring], edges, "smooth")
    p = part[pv]
    if cfg.section == "corridor":
        mats = np.where(p == FLOOR, mt.MAT["concrete"], mt.MAT["wall_paint"])
    else:
        rib = mt.MAT["coal"] if cfg.section == "rect" else mt.MAT["rock"]
        mats = np.select([p == FLOOR, p == WALL], [mt.MAT["floor"], rib], mt.MAT["roof_mesh"])
        mats = np.where(smooth & (p == FLOOR), mt.MAT["concrete"], mats)
        mats = np.where(smooth & (p != FLOOR), mt.MAT["shotcrete"], mats)
    # End walls: fans over the first and last ring.
    j = np.arange(m)
    c0, c1 = len(V), len(V) + 1
    caps = np.vstack([np.stack([np.full(m, c0), (j + 1) % m, j], -1),
                      np.stack([np.full(m, c1), (k - 1) * m + j, (k - 1) * m + (j + 1) % m], -1)])
    V = np.vstack([V, V[:m].mean(0), V[-m:].mean(0)])
    F = np.vstack([F, caps])
    mats = np.concatenate([mats, np.full(len(caps), mt.MAT["end_wall"])]).astype(np.int16)
    face_part = np.concatenate([p, np.full(len(caps), -1)])
    return (V, F, mats), face_part, grid


def mesh_panels(cfg: RoadwayConfig, grid: LiningGrid, supported: np.ndarray) -> Part:
    """Wire-mesh panels: the lining's roof and upper ribs offset ``mesh_gap`` inwards, on the rings where
    ``supported`` (contiguous runs of rings; a thin open surface, one layer of triangles)."""
    wall_top = cfg.wall_height if cfg.section == "arch" else cfg.height
    sel = (grid.part == ROOF) | ((grid.part == WALL) & (grid.prof[:, 1] >= cfg.mesh_rib_from * wall_top))
    idx = np.nonzero(sel)[0]  # contiguous in the closed profile: right rib up, roof, left rib down
    V = grid.V[:, idx] + cfg.mesh_gap * grid.N[:, idx]
    parts: list[Part] = []
    on = np.concatenate([[False], supported, [False]])
    starts, ends = np.nonzero(on[1:] & ~on[:-1])[0], np.nonzero(~on[1:] & on[:-1])[0]
    for a, b in zip(starts, ends, strict=True):
        if b - a >= 2:
            Vr = V[a:b].reshape(-1, 3)
            F = grid_faces(b - a, len(idx), closed=False)
            parts.append((Vr, F, np.full(len(F), mt.MAT["wire_mesh"], np.int16)))
    return concat(parts) if parts else (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int16))


def build_scene(cfg: RoadwayConfig, seed: int = 0) -> Scene:
    """Mesh the roadway described by ``cfg`` (deterministic for a seed)."""
    if not cfg.pieces:
        raise ConfigError("the roadway has no pieces", "roadway.pieces", "use a preset or give pieces")
    rng = np.random.default_rng([seed, 7])
    cl = build_centreline(cfg.pieces)
    edges = np.concatenate([[0.0], np.cumsum([p.length for p in cfg.pieces])])
    from lvio.datasets.sim.furniture import arch_sets, furniture, lamps_along, roof_bolts, support_stations

    branch, flat = None, None
    gaps: list[tuple[float, float, str]] = []  # (s0, s1, side): the mouth of a junction, no rib furniture there
    if cfg.junction.enabled:
        from lvio.datasets.sim.junction import level_near, plan_branch

        branch = plan_branch(cfg, cl)
        gaps.append((branch.mouth[0] - 0.3, branch.mouth[1] + 0.3, cfg.junction.side))
        flat = level_near(*branch.mouth)
    lining, face_part, grid = _lining(cfg, cl, edges, seed, flat)
    parts = [lining]
    for kind, roof_only, depth, width in (("arch_sets", False, 0.12, 0.11), ("straps", True, 0.03, 0.25)):
        st = support_stations(cfg, cl, edges, kind)
        for a, b, _ in gaps:  # no sets across the opening
            st = st[(st < a) | (st > b)]
        if len(st):
            parts += arch_sets(cfg, cl, st, roof_only, depth, width)
            parts += roof_bolts(cfg, cl, st)
    parts += furniture(cfg, cl, edges, rng, gaps)
    lamps, lamp_parts = lamps_along(cfg, cl, edges)
    parts += lamp_parts
    V, F, M = concat(parts)
    albedo = mt.triangle_albedo(M, rng)
    removable = np.zeros(len(F), bool)  # main faces a junction may cut: lining ribs and roof, wire mesh
    removable[:len(face_part)] = (face_part == WALL) | (face_part == ROOF)
    extra: list[tuple[Part, np.random.Generator, bool]] = []  # appended parts, own albedo streams
    if cfg.wire_mesh and cfg.section != "corridor":
        idx = np.clip(np.searchsorted(edges, grid.s, side="right") - 1, 0, len(cfg.pieces) - 1)
        supported = np.array([p.supports != "none" and not p.smooth for p in cfg.pieces])[idx]
        extra.append((mesh_panels(cfg, grid, supported),
                      np.random.default_rng([seed, 17]), True))
    drop = np.zeros(len(F), bool)
    for part, prng, cuttable in extra:
        Vp, Fp, Mp = part
        F = np.vstack([F, Fp + len(V)])
        V = np.vstack([V, Vp])
        M = np.concatenate([M, Mp])
        albedo = np.vstack([albedo, mt.triangle_albedo(Mp, prng)])
        removable = np.concatenate([removable, np.full(len(Fp), cuttable)])
    if branch is not None:
        from lvio.datasets.sim.junction import build_junction

        drop, (bV, bF, bM) = build_junction(cfg, cl, branch, V, F, removable, seed)
        F = np.vstack([F, bF + len(V)])
        V = np.vstack([V, bV])
        M = np.concatenate([M, bM])
        albedo = np.vstack([albedo, mt.triangle_albedo(bM, np.random.default_rng([seed, 19]))])
        drop = np.concatenate([drop, np.zeros(len(bF), bool)])
        F, M, albedo = F[~drop], M[~drop], albedo[~drop]
    segments: list[Segment] = []
    dust: list[DustCloud] = []
    for p, a, b in zip(cfg.pieces, edges[:-1], edges[1:], strict=True):
        kinds = [k for k, on in (("smooth", p.smooth), ("dark", p.dark), ("dust", p.dust),
                                 ("curve", abs(p.turn_deg) > 1e-6), ("no_lamps", not p.lamps)) if on]
        if p.stop_s > 0:
            kinds.append("stop")
        if p.supports != "none" and not p.smooth:
            kinds.append(p.supports)
        segments += [Segment(p.name, k, float(a), float(b)) for k in kinds]
        if p.dust:
            mid = 0.5 * (a + b)
            c, tan, lat, up = cl.at(np.array([mid]))
            dust.append(DustCloud(c[0] + 1.5 * up[0], np.stack([tan[0], lat[0], up[0]], -1),
                                  np.array([0.35 * (b - a), cfg.width / 2, 1.6]), 0.12))
    if branch is not None:
        segments.append(Segment(branch.name, "junction", *branch.mouth))
        segments.sort(key=lambda g: g.s0)
    return Scene(V.astype(np.float32), F.astype(np.int32), M.astype(np.int16), albedo.astype(np.float32), cl, cfg,
                 segments, lamps, dust, edges, [branch] if branch is not None else [])
