"""LiDAR front end on the simulator (lvio.datasets.sim): deskew against the true scene, degeneracy in
the smooth shotcrete stretch vs the arch-set stretch of `roadway`, LiDAR-only odometry on `tiny`."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.datasets.trajectory import Trajectory
from lvio.frontends.lidar import LidarConfig, LidarFrontend
from lvio.frontends.lidar.deskew import deskew_to_end
from lvio.frontends.lidar.odometry import LidarOnlyOdometry

from lvio.calibration import invert_T, transform_points

sim = pytest.importorskip("lvio.datasets.sim")


@pytest.fixture(scope="module")
def roadway():
    return sim.make_sim("roadway", seed=0, camera=False)


def _scan_index_at_arc(ds, s: float) -> int:
    gt = ds.ground_truth()
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(gt.p, axis=0), axis=1))]
    return int(gt.t[np.searchsorted(arc, s)] / 0.1)


def _match_with_true_map(ds, k: int, cfg: LidarConfig):
    """Local map from the 4 previous scans at their true poses; match scan k from its true pose."""
    fe = LidarFrontend(cfg, ds.calibration.T_imu_lidar)
    for j in range(k - 4, k):
        r = fe.process(ds.scan(j), ds.pose_at)
        fe.add_keyframe(r, ds.pose_at(np.array([r.proposal.t]))[0])
    return fe.process(ds.scan(k), ds.pose_at)


def test_deskew_matches_the_simulated_scene():
    ds = sim.make_sim("tiny", seed=0, camera=False, overrides=["lidar.noiseless=true"])
    T_il = ds.calibration.T_imu_lidar
    s = ds.scan(60)
    pts, t_end, T_end = deskew_to_end(s.xyz, s.t_offset, s.stamp, ds.pose_at, T_il)
    d = np.abs(ds.scene.distance(transform_points(T_end, pts).astype(np.float32)))
    d_raw = np.abs(ds.scene.distance(transform_points(T_end @ T_il, s.xyz.astype(float)).astype(np.float32)))
    assert np.percentile(d, 99) < 0.002
    assert np.percentile(d_raw, 99) > 10 * np.percentile(d, 99)


def test_degeneracy_flags_smooth_stretch_not_arches(roadway):
    """The `shotcrete` piece (s = 100-200 m) is smooth: along-track translation is degenerate there;
    the arch-set pieces (entry s < 40 m, dark s = 220-250 m) constrain every direction."""
    cfg = LidarConfig()
    seg = {s.name: (s.s0, s.s1) for s in roadway.scene.segments}
    assert seg["shotcrete"][0] <= 130 <= seg["shotcrete"][1]
    for s_arc in (130.0, 170.0):
        r = _match_with_true_map(roadway, _scan_index_at_arc(roadway, s_arc), cfg)
        h = r.health
        assert h.status == "ok" and h.n_degenerate >= 1, (s_arc, h.eigenvalues)
        d = np.array(h.degenerate_dirs)
        assert np.max(np.abs(d[:, 3])) > 0.95                     # body x: along the roadway
        v = d[np.argmax(np.abs(d[:, 3]))]
        info = r.proposal.information
        e = np.r_[0, 0, 0, v[3:] / np.linalg.norm(v[3:])]         # its pure translation axis: no information
        assert e @ info @ e < 1e-6 * np.trace(info)
        assert v @ info @ v < 1e-4 * np.trace(info)
        T_true = roadway.pose_at(np.array([h.t_end]))[0]
        err = invert_T(T_true) @ r.proposal.T_world_imu
        assert np.linalg.norm(err[:3, 3]) < 0.03                 # held at the (true) prediction
    for s_arc in (20.0, 235.0):
        r = _match_with_true_map(roadway, _scan_index_at_arc(roadway, s_arc), cfg)
        h = r.health
        assert h.status == "ok" and h.n_degenerate == 0, (s_arc, h.eigenvalues)
        assert min(h.eigenvalues) > 2 * cfg.degeneracy_threshold


def test_lidar_only_odometry_on_tiny():
    ds = sim.make_sim("tiny", seed=0, camera=False)
    s0 = ds.scan(0)
    T0 = ds.pose_at(np.array([s0.stamp + float(s0.t_offset.max())]))[0]
    odo = LidarOnlyOdometry(LidarConfig(), ds.calibration.T_imu_lidar, T_world_start=T0)
    traj = odo.run(ds.scan(k) for k in range(60))                 # 6 s, ~5 m incl. the static start
    assert len(traj) == 60
    assert odo.frontend.map.stats.keyframes >= 3                 # the robot moved: new keyframes
    gt = ds.pose_at(traj.t)
    err = np.linalg.norm(traj.matrices()[:, :3, 3] - gt[:, :3, 3], axis=1)   # same start: no alignment
    assert err.max() < 0.05, err.max()
    assert Trajectory.from_matrices(traj.t, gt).path_length > 3.0
