"""LidarOnlyOdometry: constant-velocity LiDAR-only odometry (synthetic motion, real BALM scans vs kiss-icp)."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.frontends.lidar import LidarConfig
from lvio.frontends.lidar.bench import balm_comparison
from lvio.frontends.lidar.odometry import LidarOnlyOdometry
from test_lidar_synth import constant_twist, pose, roadway_scene, vlp16_scan


def test_constant_velocity_odometry_tracks_moving_sensor():
    """1.2 m/s forward with a 10 deg/s turn through the pillared roadway, 10 Hz, points distorted."""
    scene = roadway_scene(pillars=True)
    T0 = pose(-10.0, 0.0, 1.5, 0.0)
    truth = constant_twist(T0, np.array([1.2, 0.0, 0.0]), np.array([0.0, 0.0, np.radians(10.0)]))
    scans = [vlp16_scan(scene, truth, stamp=0.1 * k, noise=0.01, seed=k) for k in range(20)]
    odo = LidarOnlyOdometry(LidarConfig(), T_world_start=truth(np.array([scans[0].t_offset.max()]))[0])
    steps = [odo.process(s) for s in scans]
    assert steps[0].result.health.status == "no map" and steps[0].keyframe
    assert all(s.result.health.status == "ok" and s.result.health.deskewed for s in steps[1:])
    assert sum(s.keyframe for s in steps) >= 5                          # 2.3 m travelled, 0.3 m keyframes
    traj = odo.trajectory
    gt = truth(traj.t)
    err = np.linalg.norm(traj.matrices()[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err.max() < 0.05, err.max()
    # the velocity model learned the motion: the last prediction was within 5 cm of the truth
    assert np.linalg.norm(odo.pose_at(np.array([traj.t[-1] + 0.1]))[0, :3, 3] - truth(np.array([traj.t[-1] + 0.1]))[0, :3, 3]) < 0.05


def test_empty_scan_keeps_going():
    from lvio.records import LidarScan

    scene = roadway_scene(pillars=True)
    truth = constant_twist(pose(), np.array([1.0, 0.0, 0.0]), np.zeros(3))
    odo = LidarOnlyOdometry(LidarConfig(), T_world_start=truth(np.array([0.1]))[0])
    odo.process(vlp16_scan(scene, truth, stamp=0.0))
    odo.process(vlp16_scan(scene, truth, stamp=0.1))
    st = odo.process(LidarScan(0.2, np.zeros((0, 3), np.float32), np.zeros(0, np.float32)))
    assert st.result.health.status == "empty scan" and not st.keyframe
    st = odo.process(vlp16_scan(scene, truth, stamp=0.3))
    assert st.result.health.status == "ok"
    assert np.linalg.norm(st.T_world_imu[:3, 3] - truth(np.array([st.t]))[0, :3, 3]) < 0.05


def test_balm_lidar_only_at_least_as_close_as_kiss_icp(shared):
    """Real BALM scans (ring-free, 75k points): both odometries against BALM's own poses."""
    folder = shared("lidar_scans", "balm_first10")
    pytest.importorskip("kiss_icp")
    b = balm_comparison(folder)
    assert b["n_scans"] == 10
    assert b["lvio_ate_m"] <= b["kiss_ate_m"], b
    assert b["lvio_ate_m"] < 0.005
