"""Simulator checks (issue 3): IMU consistency with gtsam, LiDAR on the mesh, sweep timing,
motion distortion, degeneracy of the smooth stretch, determinism, Dataset protocol."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from lvio.datasets.base import Dataset
from lvio.datasets.sim import make_sim, sim_config
from lvio.datasets.sim.dataset import SimDataset

from lvio.calibration import transform_points
from lvio.records import ImuBatch, LidarScan


@pytest.fixture(scope="module")
def clean():
    return make_sim("tiny", camera=False, overrides=["imu.noiseless=true", "lidar.noiseless=true"])


@pytest.fixture(scope="module")
def noisy():
    return make_sim("tiny", seed=3, camera=False)


def _preintegrate(ds, i0, n, params, bias=None, combined=False):
    imu, dt = ds.imu, 1.0 / ds.config.imu.rate_hz
    b = bias or gtsam.imuBias.ConstantBias()
    pim = (gtsam.PreintegratedCombinedMeasurements(params, b) if combined
           else gtsam.PreintegratedImuMeasurements(params, b))
    for k in range(i0, i0 + n):
        pim.integrateMeasurement(imu.accel[k], imu.gyro[k], dt)
    s0 = gtsam.NavState(gtsam.Rot3(imu.R[i0]), imu.p[i0], imu.v[i0])
    return pim, pim.predict(s0, b)


def _pose_error(ds, state, i1):
    dp = state.position() - ds.imu.p[i1]
    dth = gtsam.Rot3.Logmap(state.attitude().between(gtsam.Rot3(ds.imu.R[i1])))
    return dp, dth


def test_dataset_protocol_and_truth(clean):
    assert isinstance(clean, Dataset)
    assert clean.sensors == {"imu", "lidar"}
    t0, t1 = clean.time_range
    assert t0 == 0.0 and 9.0 < t1 < 30.0
    topics = clean.topics()
    assert topics["imu"].rate_hz == pytest.approx(200.0, rel=1e-6)
    assert topics["lidar"].rate_hz == pytest.approx(10.0, rel=1e-6)
    gt = clean.ground_truth()
    assert len(gt) == topics["imu"].count and np.allclose(np.diff(gt.t), 0.005)
    # Static start >= 2 s: no motion, gravity only (+9.81 on the up axis, tilted by the floor slope).
    static = clean.imu.t < 2.0
    assert np.ptp(gt.p[static], axis=0).max() < 1e-12
    assert np.allclose(np.linalg.norm(clean.imu.accel[static], axis=1), 9.81, atol=1e-9)
    assert np.abs(clean.imu.gyro[static]).max() < 1e-12
    # Moves 0.5-1.5 m/s, time ordered merged stream, windowed read.
    speed = np.linalg.norm(clean.imu.v, axis=1)
    assert 0.9 < speed.max() < 1.5
    msgs = list(clean.read(3.0, 4.0))
    stamps = [m.stamp for m in msgs]
    assert stamps == sorted(stamps) and all(3.0 <= s < 4.0 for s in stamps)
    assert sum(isinstance(m, LidarScan) for m in msgs) == 10 and sum(isinstance(m, ImuBatch) for m in msgs) == 200
    # The calibration is realistic: LiDAR above the IMU and tilted, camera optical axis forward.
    cal = clean.calibration
    assert not np.allclose(cal.T_imu_lidar, np.eye(4)) and cal.T_imu_lidar[2, 3] > 0.2
    assert np.degrees(np.arccos(cal.T_imu_lidar[2, 2])) > 1.0
    assert cal.T_imu_cam[:3, 2] @ [1, 0, 0] > 0.99  # camera z = body forward


def test_noiseless_imu_matches_gtsam_preintegration(clean):
    """Any 1 s window: < 1 mm and < 0.01 deg against the ground truth (issue 3 gate)."""
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setGyroscopeCovariance(1e-8 * np.eye(3))
    params.setAccelerometerCovariance(1e-6 * np.eye(3))
    params.setIntegrationCovariance(1e-8 * np.eye(3))
    worst_p = worst_r = 0.0
    n = len(clean.imu.t)
    for i0 in range(0, n - 201, 70):  # windows covering start, ramps, the curve, vibration, the stop
        _, state = _preintegrate(clean, i0, 200, params)
        dp, dth = _pose_error(clean, state, i0 + 200)
        worst_p, worst_r = max(worst_p, np.linalg.norm(dp)), max(worst_r, np.degrees(np.linalg.norm(dth)))
    assert worst_p < 1e-3 and worst_r < 1e-2, (worst_p, worst_r)
    # The windows did include real motion (not just rest).
    assert np.abs(clean.imu.gyro).max() > 0.05 and np.ptp(clean.imu.accel[:, 0]) > 0.5


def test_noisy_imu_within_three_sigma(noisy):
    """With noise (bias known at the window start), errors stay inside 3 sigma of gtsam's covariance."""
    cfg = noisy.config.imu
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setGyroscopeCovariance(cfg.gyro_noise_density**2 * np.eye(3))
    params.setAccelerometerCovariance(cfg.accel_noise_density**2 * np.eye(3))
    params.setIntegrationCovariance(1e-10 * np.eye(3))
    params.setBiasAccCovariance(cfg.accel_random_walk**2 * np.eye(3))
    params.setBiasOmegaCovariance(cfg.gyro_random_walk**2 * np.eye(3))
    z = []
    n = len(noisy.imu.t)
    for i0 in range(0, n - 201, 100):
        bias = gtsam.imuBias.ConstantBias(noisy.imu.accel_bias[i0], noisy.imu.gyro_bias[i0])
        pim, state = _preintegrate(noisy, i0, 200, params, bias, combined=True)
        dp, dth = _pose_error(noisy, state, i0 + 200)
        cov = pim.preintMeasCov()  # [rot, pos, vel, ba, bg] in the frame of the window start
        R0 = noisy.imu.R[i0]
        z.append(np.abs(R0.T @ dp) / np.sqrt(np.diag(cov)[3:6]))
        z.append(np.abs(dth) / np.sqrt(np.diag(cov)[0:3]))
    z = np.concatenate(z)
    assert np.mean(z < 3.0) > 0.97 and z.max() < 5.0
    assert np.mean(z) > 0.2  # noise really is there (not far below the model)
    # Turn-on biases are present and constant-plus-walk.
    assert np.abs(noisy.imu.accel_bias[0]).max() > 1e-4


def test_lidar_points_on_mesh_and_sweep_timing(clean):
    ds = clean
    k = 60  # moving at cruise speed
    scan = ds.scan(k)
    assert scan.ring.dtype == np.int16 and scan.xyz.dtype == np.float32 and scan.t_offset.dtype == np.float32
    assert set(np.unique(scan.ring)) == set(range(16))
    assert len(scan) > 20000
    # Per-point times span one sweep (0 .. 0.1 s) and increase with the firing order.
    assert scan.t_offset.min() >= 0.0 and scan.t_offset.min() < 1e-4
    assert 0.0999 < scan.t_offset.max() < 0.1
    assert np.all(np.diff(scan.t_offset) >= 0)
    # Each point, placed with the pose at its own time, lies on the mesh (< 1 mm).
    T_wi = ds.pose_at(scan.stamp + scan.t_offset.astype(float))
    T_wl = T_wi @ ds.calibration.T_imu_lidar
    pw = np.einsum("nij,nj->ni", T_wl[:, :3, :3], scan.xyz.astype(float)) + T_wl[:, :3, 3]
    d = ds.scene.distance(pw)
    assert d.max() < 1e-3  # every point (measured: < 0.1 mm)
    # Motion distortion is present: one pose for the whole sweep puts late points off the mesh
    # (on surfaces facing the motion), and the mismatch grows with the point's time in the sweep;
    # the per-point poses of the trajectory remove it (the < 1 mm check above).
    d0 = ds.scene.distance(transform_points(T_wl[0], scan.xyz.astype(float)))
    late, early = scan.t_offset > 0.08, scan.t_offset < 0.01
    assert np.percentile(d0[late], 99) > 0.05
    assert np.percentile(d0[early], 99) < 0.3 * np.percentile(d0[late], 99)
    # Wire mesh under the roof: a mix of mesh and rock returns; the panel hits that pass through are
    # the configured fraction (all of them lie on the scene mesh: the check above).
    n_mesh, n_pass = scan.meta["n_mesh"], scan.meta["n_mesh_pass"]
    assert n_mesh > 200 and n_pass / (n_pass + n_mesh) == pytest.approx(ds.config.lidar.mesh_pass, abs=0.03)


def test_wire_mesh_is_thin_geometry_off_the_rock():
    """Panels hang mesh_gap off the roof: rays that pass them end on the rock behind, not on a panel."""
    from lvio.datasets.sim import materials as mt

    ds = make_sim("tiny", camera=False, overrides=["lidar.noiseless=true", "lidar.mesh_pass=1.0"])
    scan = ds.lidar.scan(60)
    assert scan.meta["n_mesh"] == 0 and scan.meta["n_mesh_pass"] > 1000
    T_wl = ds.pose_at(scan.stamp + scan.t_offset.astype(float)) @ ds.calibration.T_imu_lidar
    pw = np.einsum("nij,nj->ni", T_wl[:, :3, :3], scan.xyz.astype(float)) + T_wl[:, :3, 3]
    assert ds.scene.distance(pw).max() < 1e-3
    panels = ds.scene.material == mt.MAT["wire_mesh"]
    assert panels.sum() > 1000
    # Vertical rays up the roadway meet a panel (or steel: sets, bolts) mesh_gap below the rock.
    c, _, lat, up = ds.scene.centreline.at(np.arange(9.0, 17.0, 0.13))
    o = c + 0.3 * lat + 1.0 * up
    t, prim, _ = ds.scene.cast(o, up)
    on_panel = ds.scene.material[prim] == mt.MAT["wire_mesh"]
    assert on_panel.mean() > 0.7
    from lvio._open3d import o3d

    rc = o3d.t.geometry.RaycastingScene()  # the scene without the panels
    rc.add_triangles(o3d.core.Tensor(ds.scene.vertices), o3d.core.Tensor(ds.scene.triangles[~panels].astype(np.uint32)))
    rock = rc.cast_rays(o3d.core.Tensor(np.hstack([o, up]).astype(np.float32)))["t_hit"].numpy()
    np.testing.assert_allclose((rock - t)[on_panel], ds.config.roadway.mesh_gap, atol=2e-3)


def test_corridor_corner_yaw_rate_and_imu_consistency():
    """The corridor's 1.6 m-radius corner turns at ~0.5 rad/s and the noiseless IMU still reproduces
    the truth through gtsam preintegration there (< 1 mm, < 0.01 deg over 1 s windows)."""
    ds = make_sim("corridor", camera=False, overrides=["imu.noiseless=true"])
    yaw = np.abs(ds.imu.gyro[:, 2])
    assert 0.45 <= yaw.max() <= 0.6, yaw.max()
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setGyroscopeCovariance(1e-8 * np.eye(3))
    params.setAccelerometerCovariance(1e-6 * np.eye(3))
    params.setIntegrationCovariance(1e-8 * np.eye(3))
    worst_p = worst_r = 0.0
    i_peak = int(np.argmax(yaw))
    for i0 in range(i_peak - 400, i_peak + 201, 30):  # windows through the whole corner
        _, state = _preintegrate(ds, i0, 200, params)
        dp, dth = _pose_error(ds, state, i0 + 200)
        worst_p, worst_r = max(worst_p, np.linalg.norm(dp)), max(worst_r, np.degrees(np.linalg.norm(dth)))
    assert worst_p < 1e-3 and worst_r < 1e-2, (worst_p, worst_r)


def test_noisy_lidar_dropouts_noise_intensity(noisy):
    scan = noisy.scan(60)
    rays = scan.meta["n_rays"]
    assert 0.5 * rays < len(scan) < 0.99 * rays  # grazing / dark / long-range returns are dropped
    T_wi = noisy.pose_at(scan.stamp + scan.t_offset.astype(float))
    T_wl = T_wi @ noisy.calibration.T_imu_lidar
    pw = np.einsum("nij,nj->ni", T_wl[:, :3, :3], scan.xyz.astype(float)) + T_wl[:, :3, 3]
    d = noisy.scene.distance(pw)
    assert 0.01 < np.median(d) < 0.04  # range noise sigma 3 cm (distance to the surface ~ |N(0, 3 cm)|)
    assert scan.intensity.min() >= 0 and scan.intensity.max() <= 255
    assert np.ptp(scan.intensity) > 30  # albedo and incidence vary


def test_determinism():
    a = make_sim("tiny", seed=5, camera=False)
    b = make_sim("tiny", seed=5, camera=False)
    c = make_sim("tiny", seed=6, camera=False)
    np.testing.assert_array_equal(a.imu.accel, b.imu.accel)
    np.testing.assert_array_equal(a.scene.vertices, b.scene.vertices)
    sa, sb = a.scan(40), b.scan(40)
    b.scan(10)  # random access order does not matter
    np.testing.assert_array_equal(sa.xyz, sb.xyz)
    np.testing.assert_array_equal(sa.intensity, sb.intensity)
    assert not np.array_equal(a.imu.accel, c.imu.accel)


def test_overrides_and_errors():
    cfg = sim_config("corridor", seed=2, camera=(160, 90, 5.0), overrides=["lidar.range_sigma=0.01"])
    assert cfg.camera.width == 160 and cfg.lidar.range_sigma == 0.01 and cfg.seed == 2
    from lvio.errors import ConfigError

    with pytest.raises(ConfigError, match="preset"):
        make_sim("nope")
    with pytest.raises(ConfigError, match="lidar.nonsense"):
        sim_config("tiny", overrides=["lidar.nonsense=1"])
    assert isinstance(make_sim("tiny", camera=False, overrides=["lidar.enabled=false"]), SimDataset)


def test_time_offsets_follow_the_calibration_convention():
    """t_imu = t_sensor + time_offset[sensor]: stamps shift, the truth does not."""
    ds = make_sim("tiny", camera=(64, 36, 5.0), overrides=["lidar.time_offset=0.02", "camera.time_offset=-0.01"])
    assert ds.calibration.time_offset == {"lidar": 0.02, "camera": -0.01}
    scan = ds.scan(30)
    assert scan.stamp + ds.calibration.time_offset["lidar"] == pytest.approx(scan.meta["t_true"], abs=1e-12)
    img = ds.image(4)
    assert img.stamp + ds.calibration.time_offset["camera"] == pytest.approx(ds.camera.info[4].t, abs=1e-12)
    assert ds.topics()["lidar"].t_start == pytest.approx(-0.02) and ds.time_range[0] == pytest.approx(-0.02)


def test_images_deterministic():
    a = make_sim("tiny", seed=1, camera=(96, 54, 5.0))
    b = make_sim("tiny", seed=1, camera=(96, 54, 5.0))
    np.testing.assert_array_equal(a.image(20).array, b.image(20).array)
    assert not np.array_equal(a.image(20).array, a.camera.render(a.camera.info[20].t, 21).array)


@pytest.mark.slow
def test_parallel_rendering_gives_the_same_stream():
    a = make_sim("tiny", seed=2, camera=(96, 54, 10.0))
    b = make_sim("tiny", seed=2, camera=(96, 54, 10.0), workers=2)
    try:
        ma, mb = list(a.read(4.0, 4.6)), list(b.read(4.0, 4.6))
    finally:
        b.close()
    assert [type(m) for m in ma] == [type(m) for m in mb] and [m.stamp for m in ma] == [m.stamp for m in mb]
    for x, y in zip(ma, mb, strict=True):
        if isinstance(x, LidarScan):
            np.testing.assert_array_equal(x.xyz, y.xyz)
        elif not isinstance(x, ImuBatch):
            np.testing.assert_array_equal(x.array, y.array)
    assert len(b.camera.info) == 6  # frame health came back from the workers
