"""Mine furniture with real geometry: U-steel arch sets / W-straps, roof bolts with plates, cables on
hangers, ventilation duct, belt conveyor, equipment boxes with reflective plates, corridor doors,
mine lamps. Everything is placed along the centreline in (lateral, up) section coordinates.
Wire-mesh panels are built from the lining grid (roadway.mesh_panels); rib furniture (cables,
conveyor, boxes) and the supports leave a gap at a junction's mouth.
"""

from __future__ import annotations

import numpy as np
from lvio.datasets.sim import materials as mt
from lvio.datasets.sim.mesh import Part, boxes, tube
from lvio.datasets.sim.presets import RoadwayConfig
from lvio.datasets.sim.roadway import (
    FLOOR,
    ROOF,
    Centreline,
    Lamp,
    piece_flags,
    profile_normals,
    section_profile,
)


def support_stations(cfg: RoadwayConfig, cl: Centreline, edges: np.ndarray, kind: str) -> np.ndarray:
    s = np.arange(1.0, cl.length - 0.5, cfg.support_spacing)
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(cfg.pieces) - 1)
    ok = np.array([p.supports == kind and not p.smooth for p in cfg.pieces])[idx]
    return s[ok]


def arch_sets(cfg: RoadwayConfig, cl: Centreline, stations: np.ndarray, roof_only: bool,
               depth: float, width: float) -> list[Part]:
    """U-steel sets (walls + roof) or W-straps (roof only) as rectangular members along the profile."""
    prof, part = section_profile(cfg)
    keep = part == ROOF if roof_only else part != FLOOR
    # Walk the profile from the right floor corner round to the left one (closed list is rolled).
    idx = np.nonzero(keep)[0]
    path2 = prof[idx]
    nrm2 = profile_normals(prof)[idx]
    if not roof_only:  # close the gap to the left floor corner
        path2 = np.vstack([path2, [prof[0]]])
        nrm2 = np.vstack([nrm2, [[1.0, 0.0]]])
    member = np.array([[0.0, -width / 2], [depth, -width / 2], [depth, width / 2], [0.0, width / 2]])
    out = []
    xyz, tan, lat, up = cl.at(stations)
    for c, t, la, u in zip(xyz, tan, lat, up, strict=True):
        path = c + path2[:, :1] * la + path2[:, 1:] * u
        n1 = nrm2[:, :1] * la + nrm2[:, 1:] * u
        n2 = np.tile(t, (len(path), 1))
        out.append(tube(path, n1, n2, member, mt.MAT["steel"], closed_profile=True, caps=True))
    return out


def roof_bolts(cfg: RoadwayConfig, cl: Centreline, stations: np.ndarray) -> list[Part]:
    prof, part = section_profile(cfg)
    roof = np.nonzero(part == ROOF)[0]
    pick = roof[np.linspace(0, len(roof) - 1, cfg.bolt_rows + 2).round().astype(int)[1:-1]]
    nrm = profile_normals(prof)[pick]
    xyz, tan, lat, up = cl.at(stations + cfg.support_spacing / 2)
    P = xyz[:, None] + prof[pick, 0][None, :, None] * lat[:, None] + prof[pick, 1][None, :, None] * up[:, None]
    N = nrm[None, :, :1] * lat[:, None] + nrm[None, :, 1:] * up[:, None]
    T = np.broadcast_to(tan[:, None], P.shape)
    B = np.cross(N, T)
    axes = np.stack([T, B, N], axis=-1).reshape(-1, 3, 3)
    P, N = P.reshape(-1, 3), N.reshape(-1, 3)
    gap = cfg.mesh_gap if cfg.wire_mesh and cfg.section != "corridor" else 0.0  # plates hold the mesh
    plates = boxes(P + (gap + 0.006) * N, axes, [0.075, 0.075, 0.006], mt.MAT["steel"])
    tails = boxes(P + 0.04 * N, axes, [0.012, 0.012, 0.035], mt.MAT["steel"])
    return [plates, tails]


def _along(cl: Centreline, s: np.ndarray, y: float, z: np.ndarray | float) -> tuple[np.ndarray, ...]:
    xyz, tan, lat, up = cl.at(s)
    return xyz + y * lat + np.asarray(z).reshape(-1, 1) * up, tan, lat, up


def _circle(r: float, n: int) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


def _outside(s: np.ndarray, gaps: list[tuple[float, float, str]], side: str) -> np.ndarray:
    ok = np.ones(len(s), bool)
    for a, b, g_side in gaps:
        if g_side == side:
            ok &= (s < a) | (s > b)
    return ok


def _runs(s: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    """Contiguous runs of ``s`` where ``ok`` (continuous furniture is split at the gaps)."""
    cut = np.nonzero(np.diff(ok.astype(int)) != 0)[0] + 1
    return [r for r, o in zip(np.split(s, cut), np.split(ok, cut), strict=True) if o[0] and len(r) >= 2]


def furniture(cfg: RoadwayConfig, cl: Centreline, edges: np.ndarray, rng: np.random.Generator,
              gaps: list[tuple[float, float, str]] = ()) -> list[Part]:
    """Continuous and periodic furniture; ``gaps`` (s0, s1, 'left'/'right'): no rib furniture on that side there."""
    parts: list[Part] = []
    half, L = cfg.width / 2, cl.length
    roof_h = cfg.height if cfg.section != "arch" else cfg.wall_height + half
    s_all = np.arange(0.3, L - 0.3, 0.25)
    if cfg.duct:  # ventilation duct, 0.8 m diameter, right upper corner, continuous
        y = -(half - 0.55) if cfg.section == "rect" else -(half - 0.9)
        z = roof_h - 0.55 if cfg.section == "rect" else cfg.wall_height + 0.75
        path, _, lat, up = _along(cl, s_all, y, z)
        parts.append(tube(path, lat, up, _circle(0.4, 16), mt.MAT["duct"], caps=True))
    if cfg.cables:  # three cables on hangers (every 2 m) along the left rib, sagging between hangers
        for run in _runs(s_all, _outside(s_all, gaps, "left")):
            sag = 0.04 * 4 * (run % 2.0) / 2.0 * (1 - (run % 2.0) / 2.0)
            for k, h in enumerate((1.55, 1.7, 1.85)):
                path, _, lat, up = _along(cl, run, half - 0.12 - 0.03 * k, h - sag)
                parts.append(tube(path, lat, up, _circle(0.02, 6), mt.MAT["cable"], caps=True))
        sh = np.arange(1.0, L - 1.0, 2.0)
        sh = sh[_outside(sh, gaps, "left")]
        c, tan, lat, up = _along(cl, sh, half - 0.08, 1.9)
        parts.append(boxes(c, np.stack([tan, lat, up], -1), [0.015, 0.08, 0.02], mt.MAT["steel"]))
    if cfg.conveyor:  # belt conveyor along the right rib: rails + belt continuous, stands every 1.5 m
        yc = -(half - 0.75)
        for run in _runs(s_all, _outside(s_all, gaps, "right")):
            for dy in (-0.5, 0.5):
                path, _, lat, up = _along(cl, run, yc + dy, 0.75)
                parts.append(tube(path, lat, up, np.array([[-0.03, -0.06], [0.03, -0.06], [0.03, 0.06],
                                                           [-0.03, 0.06]]), mt.MAT["steel"], caps=True))
            path, _, lat, up = _along(cl, run, yc, 0.83)
            parts.append(tube(path, lat, up, np.array([[-0.45, -0.01], [0.45, -0.01], [0.45, 0.01], [-0.45, 0.01]]),
                              mt.MAT["belt"], caps=True))
        st = np.arange(1.0, L - 1.0, 1.5)
        st = st[~piece_flags(cfg, st, edges, "smooth") & _outside(st, gaps, "right")]
        for dy in (-0.5, 0.5):
            c, tan, lat, up = _along(cl, st, yc + dy, 0.36)
            parts.append(boxes(c, np.stack([tan, lat, up], -1), [0.03, 0.03, 0.36], mt.MAT["steel"]))
        c, tan, lat, up = _along(cl, st, yc, 0.78)
        parts.append(boxes(c, np.stack([tan, lat, up], -1), [0.06, 0.5, 0.05], mt.MAT["steel"]))
    if cfg.boxes_every > 0:  # equipment boxes against the left rib, every few tens of metres
        sb = np.arange(cfg.boxes_every * 0.6, L - 2.0, cfg.boxes_every)
        sb = sb[~piece_flags(cfg, sb, edges, "smooth")]
        if len(sb):
            sb = sb + rng.uniform(-1.0, 1.0, len(sb))
            hx = rng.uniform(0.4, 0.7, len(sb))
            ok = _outside(sb - hx, gaps, "left") & _outside(sb + hx, gaps, "left")
            sb, hx = sb[ok], hx[ok]
            c, tan, lat, up = _along(cl, sb, half - 0.4, 0.45)
            parts.append(boxes(c, np.stack([tan, lat, up], -1), np.stack([hx, np.full_like(hx, 0.35),
                                                                          np.full_like(hx, 0.45)], -1),
                               mt.MAT["box"]))
            c, tan, lat, up = _along(cl, sb, half - 0.76, 0.7)  # a reflective warning plate on each
            parts.append(boxes(c, np.stack([tan, lat, up], -1), [0.15, 0.005, 0.1], mt.MAT["reflector"]))
    if cfg.section == "corridor" and cfg.doors_every > 0:  # door leaves + frames, alternating walls
        sd = np.arange(cfg.doors_every / 2, L - 2.0, cfg.doors_every)
        side = np.where(np.arange(len(sd)) % 2 == 0, 1.0, -1.0)
        for sgn in (1.0, -1.0):
            sel = sd[side == sgn]
            if not len(sel):
                continue
            y = sgn * (half - 0.02)
            c, tan, lat, up = _along(cl, sel, y, 1.0)
            ax = np.stack([tan, lat, up], -1)
            parts.append(boxes(c, ax, [0.45, 0.025, 1.0], mt.MAT["door"]))
            for dx in (-0.5, 0.5):
                c2, *_ = _along(cl, sel + dx, sgn * (half - 0.04), 1.05)
                parts.append(boxes(c2, ax, [0.05, 0.04, 1.05], mt.MAT["wall_paint"]))
            c3, *_ = _along(cl, sel, sgn * (half - 0.04), 2.13)
            parts.append(boxes(c3, ax, [0.55, 0.04, 0.05], mt.MAT["wall_paint"]))
    return parts


def lamps_along(cfg: RoadwayConfig, cl: Centreline, edges: np.ndarray) -> tuple[list[Lamp], list[Part]]:
    half = cfg.width / 2
    roof_h = cfg.height if cfg.section != "arch" else cfg.wall_height + 0.8 * half
    y = half - 0.35 if cfg.section != "arch" else 0.6 * half
    sl = np.arange(cfg.lamp_spacing / 2, cl.length - 1.0, cfg.lamp_spacing) if cfg.lamp_spacing > 0 else np.zeros(0)
    sl = sl[piece_flags(cfg, sl, edges, "lamps")] if len(sl) else sl
    if not len(sl):
        return [], []
    c, tan, lat, up = _along(cl, sl, y, roof_h - 0.2)
    part = boxes(c, np.stack([tan, lat, up], -1), [0.15, 0.05, 0.05], mt.MAT["lamp"])
    lamps = [Lamp(p - np.array([0, 0, 0.08]), cfg.lamp_power) for p in c]
    return lamps, [part]
