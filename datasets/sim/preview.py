"""preview.png: top view of the roadway with its named segments, plus lit / dark / back-lit frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lvio.datasets.sim.dataset import SimDataset

SEGMENT_COLOURS = {"smooth": "tab:cyan", "dark": "black", "dust": "tab:brown", "stop": "tab:red",
                   "curve": "tab:purple", "straps": "tab:olive", "arch_sets": "tab:gray", "no_lamps": "tab:blue",
                   "junction": "tab:orange"}


def _time_at_s(ds: SimDataset, s_target: float) -> float:
    t = np.arange(0.0, ds.duration, 0.05)
    return float(t[int(np.argmin(np.abs(ds.trajectory.speed.s(t) - s_target)))])


def sample_times(ds: SimDataset) -> dict[str, float]:
    """True times of a lit, a dark and a back-lit view (when the roadway has them)."""
    cl = ds.scene.centreline
    out: dict[str, float] = {}
    lit = [g for g in ds.scene.segments if g.kind in ("arch_sets", "straps")]
    if lit:
        g = lit[0]
        out["lit"] = _time_at_s(ds, g.s0 + 0.5 * (g.s1 - g.s0))
    dark = ds.scene.segments_of("dark")
    if dark:
        out["dark"] = _time_at_s(ds, 0.5 * (dark[0].s0 + dark[0].s1))
    s_lo, s_hi = ds.trajectory.speed.s(np.array([0.0, ds.duration]))
    for br in ds.scene.branches:  # approaching a junction: its mouth ahead on the side
        s_view = 0.5 * (br.mouth[0] + br.mouth[1]) - 4.0
        if s_lo + 1.0 < s_view < s_hi - 1.0:
            out["junction"] = _time_at_s(ds, s_view)
            break
    for lamp in ds.scene.lamps:  # a lamp ~9 m ahead of the robot: back-lit view
        s_l = float(cl.s[int(np.argmin(np.linalg.norm(cl.xyz[:, :2] - lamp.position[:2], axis=1)))])
        if s_lo + 1.0 < s_l - 9.0 < s_hi - 1.0:
            out["back-lit"] = _time_at_s(ds, s_l - 9.0)
            break
    return out


def write_preview(ds: SimDataset, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from lvio.datasets.sim.camera import CameraSim

    cam = ds.camera or CameraSim(ds.scene, ds.trajectory, ds.calibration, ds.config.camera, ds.config.seed)
    frames = {name: cam.render(t, 900_000 + i) for i, (name, t) in enumerate(sample_times(ds).items())}
    fig = plt.figure(figsize=(14, 8 if frames else 6))
    ax = fig.add_subplot(2 if frames else 1, 1, 1)
    cl = ds.scene.centreline
    _, _, lat, _ = cl.at(cl.s)
    half = ds.config.roadway.width / 2
    for sgn in (1, -1):
        w = cl.xyz + sgn * half * lat
        ax.plot(w[:, 0], w[:, 1], color="0.5", lw=0.8)
    for br in ds.scene.branches:  # branch ribs from the main rib line to the closed end
        half_w = ds.config.roadway.width / 2
        ends = [br.origin + br.length * br.direction + sgn * half_w * br.lateral for sgn in (1, -1)]
        alpha = np.radians(ds.config.roadway.junction.angle_deg)
        side = 1.0 if ds.config.roadway.junction.side == "left" else -1.0
        for sgn, end in zip((1, -1), ends, strict=True):
            u0 = half_w * (1 - sgn * side * np.cos(alpha)) / np.sin(alpha)  # where this rib leaves the main rib
            a = br.origin + u0 * br.direction + sgn * half_w * br.lateral
            ax.plot([a[0], end[0]], [a[1], end[1]], color="0.5", lw=0.8)
        ax.plot([ends[0][0], ends[1][0]], [ends[0][1], ends[1][1]], color="0.3", lw=1.5)
        tip = br.origin + br.length * br.direction
        ax.annotate(f"{br.name} ({br.length:.0f} m stub)", tip[:2], fontsize=8, xytext=(5, 5), textcoords="offset points")
    gt = ds.ground_truth()
    ax.plot(gt.p[:, 0], gt.p[:, 1], color="tab:green", lw=1.0, label="trajectory (IMU)")
    done = set()
    for g in ds.scene.segments:
        sel = (cl.s >= g.s0) & (cl.s <= g.s1)
        col = SEGMENT_COLOURS.get(g.kind, "tab:orange")
        lw = 7 if g.kind in ("smooth", "dark", "dust", "stop", "junction") else 3
        ax.plot(cl.xyz[sel, 0], cl.xyz[sel, 1], color=col, lw=lw, alpha=0.45,
                label=g.kind if g.kind not in done else None, solid_capstyle="butt")
        done.add(g.kind)
    if ds.scene.lamps:
        lp = np.array([lamp.position for lamp in ds.scene.lamps])
        ax.scatter(lp[:, 0], lp[:, 1], marker="*", color="gold", edgecolor="k", s=80, zorder=5, label="mine lamp")
    for g in ds.scene.segments:
        if g.kind in ("smooth", "dark", "dust", "stop"):
            c, *_ = cl.at(np.array([0.5 * (g.s0 + g.s1)]))
            ax.annotate(f"{g.name} ({g.kind})", c[0, :2], fontsize=8, xytext=(5, 8), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"sim:{ds.config.preset}  {cl.length:.0f} m, {ds.duration:.0f} s, seed {ds.config.seed}")
    ax.legend(loc="lower right", fontsize=7, ncol=3)
    for i, (name, img) in enumerate(frames.items()):
        a = fig.add_subplot(2, max(3, len(frames)), max(3, len(frames)) + i + 1)
        arr = img.array[..., ::-1] if img.array.ndim == 3 else img.array
        a.imshow(arr, cmap="gray", vmin=0, vmax=255)
        a.set_title(f"{name}: t={img.stamp:.1f} s, mean {img.array.mean():.0f}/255", fontsize=9)
        a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
