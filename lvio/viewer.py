"""rerun viewer for a run: live pose and path, the deskewed scan by feature class, the local map,
degenerate directions as arrows, and health time series (rerun-sdk 0.41).

Modes: ``spawn`` (a native viewer), ``save`` (an .rrd file), ``serve`` (gRPC + web viewer on localhost,
for headless machines). Entity layout::

    world/body            Transform3D of T_world_imu (+ axes)
    world/path            LineStrips3D of all poses so far
    world/body/scan/*     deskewed points (IMU frame): points (grey), edge (red), plane (blue)
    world/map             local map (every ``map_every`` keyframes)
    world/body/degenerate Arrows3D of the degenerate translation directions (body frame)
    health/*              Scalars: ms per stage, correspondences, min eigenvalue, speed
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

COLORS = {"points": (150, 150, 150), "edge": (230, 40, 40), "plane": (40, 110, 230)}


class Viewer:
    def __init__(self, mode: str = "save", path: str | None = None, map_every: int = 10,
                 max_points: int = 20000):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("lvio")
        if mode == "save":
            self.rec.save(path or "lvio.rrd")
        elif mode == "spawn":
            self.rec.spawn()
        elif mode == "serve":
            url = self.rec.serve_grpc()
            rr.serve_web_viewer(open_browser=False, connect_to=url)
            log.warning("rerun web viewer serving %s (open the printed web address in a browser)", url)
        else:
            raise ValueError(f"unknown viewer mode {mode!r}")
        self.map_every = map_every
        self.max_points = max_points
        self.path: list[np.ndarray] = []
        self._kf = 0
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def log_scan(self, out, est=None) -> None:
        """Log one :class:`lvio.pipeline.ScanOutput` (``est``: the Estimator, for the map)."""
        rr, rec = self.rr, self.rec
        T = out.T_world_imu
        if not np.all(np.isfinite(T)):
            return
        rec.set_time("sensor_time", duration=float(out.t))
        rec.log("world/body", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log("world/body/axes", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=np.eye(3) * 0.5,
                                               colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
        self.path.append(T[:3, 3].copy())
        rec.log("world/path", rr.LineStrips3D([np.array(self.path)], colors=[(255, 200, 0)]))
        if out.lidar is not None:
            for name, pts in out.lidar.features_imu.items():
                if len(pts) == 0:
                    continue
                step = max(1, len(pts) // self.max_points)
                rec.log(f"world/body/scan/{name}", rr.Points3D(pts[::step], colors=COLORS.get(name, (200, 200, 200)),
                                                             radii=0.03 if name == "points" else 0.06))
            dirs = np.asarray(out.lidar.health.degenerate_dirs, dtype=float).reshape(-1, 6)
            vec = dirs[:, 3:] * 3.0
            rec.log("world/body/degenerate", rr.Arrows3D(origins=np.zeros((len(vec), 3)), vectors=vec,
                                                         colors=(255, 0, 255)))
        h = out.health
        for name in ("frontend_ms", "smoother_ms", "total_ms", "correspondences", "min_eigenvalue", "speed",
                     "n_degenerate", "residual_rms"):
            v = float(getattr(h, name))
            if np.isfinite(v):
                rec.log(f"health/{name}", rr.Scalars(v))
        if out.keyframe:
            self._kf += 1
            if est is not None and self._kf % self.map_every == 0:
                m = est.map_points()
                if len(m):
                    rec.log("world/map", rr.Points3D(m, colors=(120, 200, 120), radii=0.04))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
