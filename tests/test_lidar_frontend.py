"""LiDAR front end on synthetic VLP-16 scans with known answers (open3d raycasting, tests/test_lidar_synth.py)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from lvio.frontends.lidar import LidarConfig, LidarFrontend
from lvio.frontends.lidar.deskew import deskew_to_end
from lvio.frontends.lidar.features import ring_features
from lvio.frontends.lidar.range_image import project
from lvio.frontends.lidar.segmentation import segment
from scipy.spatial.transform import Rotation
from test_lidar_synth import constant_twist, pose, roadway_scene, vlp16_scan

from lvio._open3d import o3d
from lvio.calibration import invert_T, make_T, transform_points
from lvio.records import LidarScan

T_IMU_LIDAR = make_T(Rotation.from_euler("xyz", [0.5, -2.0, 1.0], degrees=True).as_matrix(), [0.1, 0.0, 0.3])


def _still(T):
    return constant_twist(T, np.zeros(3), np.zeros(3))


@pytest.fixture(scope="module")
def pillars():
    return roadway_scene(pillars=True)


@pytest.fixture(scope="module")
def plain():
    return roadway_scene(length=400.0, pillars=False)      # end walls beyond the 100 m range gate


def _err(T_true, T_est):
    d = invert_T(T_true) @ T_est
    return np.linalg.norm(d[:3, 3]), np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())


def _surface_distance(scene_mesh_scene, pts_world):
    return scene_mesh_scene.compute_distance(o3d.core.Tensor(pts_world.astype(np.float32))).numpy()


def test_deskew_removes_known_distortion(pillars):
    """1.5 m/s + 30 deg/s yaw during the sweep: full SE(3) deskew puts every point back on the walls."""
    T0 = pose(yaw_deg=5.0)
    v, w = np.array([1.5, 0.2, 0.0]), np.array([0.0, 0.0, np.radians(30.0)])
    imu_at = constant_twist(T0, v, w)                                  # T_world_imu(t)
    scan = vlp16_scan(pillars, lambda t: imu_at(t) @ T_IMU_LIDAR)      # the LiDAR rides on the IMU
    pts_imu, t_end, T_end = deskew_to_end(scan.xyz, scan.t_offset, scan.stamp, imu_at, T_IMU_LIDAR)
    assert t_end == pytest.approx(scan.stamp + float(scan.t_offset.max()))
    d_fixed = _surface_distance(pillars, transform_points(T_end, pts_imu))
    raw_world = transform_points(T_end @ T_IMU_LIDAR, scan.xyz.astype(float))
    d_raw = _surface_distance(pillars, raw_world)
    # rotation-only deskew (LIO-SAM style) leaves the translation part of the distortion
    R_only = lambda t: np.concatenate([imu_at(t)[:, :3], np.tile([[[0, 0, 0, 1.0]]], (len(t), 1, 1))], 1)  # noqa: E731
    R_only_T = lambda t: (lambda T: (T.__setitem__((slice(None), slice(0, 3), 3), T0[:3, 3]), T)[1])(R_only(t))  # noqa: E731
    p_rot, _, T_end_r = deskew_to_end(scan.xyz, scan.t_offset, scan.stamp, R_only_T, T_IMU_LIDAR)
    T_end_r[:3, 3] = T_end[:3, 3]
    d_rot = _surface_distance(pillars, transform_points(T_end_r, p_rot))
    assert np.percentile(d_raw, 90) > 0.05                             # the distortion is real
    assert np.percentile(d_fixed, 99) < 0.005                          # and removed to < 5 mm
    assert np.percentile(d_rot, 90) > 5 * np.percentile(d_fixed, 90)   # translation matters


def test_segmentation_drops_small_floating_clusters():
    box = roadway_scene(pillars=False)
    mesh = o3d.geometry.TriangleMesh()
    # above the sensor (not in the ground rows: a horizontal cube top there reads as ground, as in LeGO-LOAM)
    centres = np.array([[3.0, 0.5, 1.8], [-4.0, -0.8, 2.0], [0.5, 1.3, 2.2], [-2.0, 1.0, 0.9]])
    for c in centres:
        m = o3d.geometry.TriangleMesh.create_box(0.06, 0.06, 0.06)
        m.translate(c - 0.03)
        mesh += m
    box.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    scan = vlp16_scan(box, _still(pose()))
    xyz = scan.xyz.astype(float)
    img = project(xyz, scan.ring, 16, 1800)
    seg = segment(img, xyz, LidarConfig())
    world = xyz + pose()[:3, 3]
    on_cube = (np.abs(world[None] - centres[:, None]).max(axis=2) < 0.05).any(axis=0)
    kept_idx = img.index[seg.kept]
    assert on_cube.sum() >= 3                                          # some rays hit the cubes
    assert not np.isin(np.flatnonzero(on_cube), kept_idx).any()        # all dropped as noise
    assert seg.kept.sum() > 0.9 * img.valid.sum()                      # walls, floor, roof survive
    assert seg.ground[:8].sum() > 1000 and not seg.ground[8:].any()


def test_features_on_known_geometry(plain):
    """Plain box roadway: edges lie on the four corner lines of the cross-section, planes on the faces."""
    cfg = LidarConfig()
    T = pose()
    scan = vlp16_scan(plain, _still(T))
    fe = LidarFrontend(cfg)
    res = fe.process(scan, _still(T))
    h = res.health
    assert h.status == "no map" and h.deskewed and not h.ring_free
    edges_w = transform_points(T, res.features_imu["edge"])
    planes_w = transform_points(T, res.features_imu["plane"])
    # the corners: y = +-2 (walls), z = 0 (floor) / 3 (roof)
    d_corner = np.min(np.stack([np.hypot(np.abs(edges_w[:, 1]) - 2.0, edges_w[:, 2] - z) for z in (0.0, 3.0)]), axis=0)
    assert h.edge_features >= 8
    assert np.mean(d_corner < 0.15) > 0.9
    on_face = np.minimum(np.abs(np.abs(planes_w[:, 1]) - 2.0), np.minimum(np.abs(planes_w[:, 2]), np.abs(planes_w[:, 2] - 3.0)))
    assert h.plane_features > 10 * h.edge_features
    assert np.percentile(on_face, 99) < 0.02
    # edges come from non-ground points only
    img = project(scan.xyz.astype(float), scan.ring, 16, 1800)
    seg = segment(img, scan.xyz.astype(float), cfg)
    e_idx, _, st = ring_features(img, seg.kept, seg.ground, cfg)
    ground_idx = img.index[seg.ground]
    assert not np.isin(e_idx, ground_idx).any()
    assert st.parallel > 0                                          # grazing floor returns are rejected


def test_occlusion_rejects_far_side_of_depth_jumps(pillars):
    cfg = LidarConfig()
    scan = vlp16_scan(pillars, _still(pose()))
    xyz = scan.xyz.astype(float)
    img = project(xyz, scan.ring, 16, 1800)
    seg = segment(img, xyz, cfg)
    e_idx, p_idx, st = ring_features(img, seg.kept, seg.ground, cfg)
    assert st.occluded > 50                                          # the pillars occlude the walls
    # no feature sits right behind a pillar edge: the next column is not > 0.3 m nearer, and no
    # column 2-3 away is > 1 m nearer (grazing walls change range by ~0.1 m per column: not occlusion)
    feat = np.concatenate([e_idx, p_idx])
    rr, cc = np.nonzero(np.isin(img.index, feat))
    r = img.range
    for off in (-3, -2, -1, 1, 2, 3):
        nb = r[rr, (cc + off) % 1800]
        jump = 0.3 if abs(off) == 1 else 1.0
        assert not np.any(np.isfinite(nb) & (r[rr, cc] - nb > jump)), off


@pytest.mark.parametrize("ring_free", [False, True])
def test_matching_recovers_known_offset(pillars, ring_free):
    """Map from a scan at T0; the next scan is 0.3 m / 2 deg away; matching from T0 finds it."""
    T0, T1 = pose(), pose(0.3, 0.1, 1.55, 2.0)
    # ring-free path: a dense 64-beam pattern (k-NN PCA needs neighbours across beams), rings dropped
    el = np.linspace(-25.0, 25.0, 64) if ring_free else np.arange(-15.0, 15.1, 2.0)
    s0 = vlp16_scan(pillars, _still(T0 @ T_IMU_LIDAR), noise=0.02, seed=1, elevations_deg=el)
    s1 = vlp16_scan(pillars, _still(T1 @ T_IMU_LIDAR), noise=0.02, seed=2, elevations_deg=el)
    if ring_free:
        s0, s1 = (dataclasses.replace(s, ring=None, t_offset=None) for s in (s0, s1))
    fe = LidarFrontend(LidarConfig(), T_IMU_LIDAR)
    r0 = fe.process(s0, _still(T0))
    fe.add_keyframe(r0, T0)
    r1 = fe.process(s1, _still(T0))
    h = r1.health
    assert h.status == "ok" and r1.proposal.ok and h.converged and h.ring_free == ring_free
    assert h.corr_plane > 300
    dt, dr = _err(T1, r1.proposal.T_world_imu)
    assert dt < 0.04 and dr < 0.3, (dt, dr)
    assert h.correction_translation == pytest.approx(np.linalg.norm(T1[:3, 3] - T0[:3, 3]), abs=0.05)
    assert h.residual_rms < 0.05
    assert set(h.__dataclass_fields__) >= {"ms_deskew", "ms_features", "ms_match", "eigenvalues"}


def test_degeneracy_flags_plain_roadway_not_pillared(plain, pillars):
    """Plain straight box: the along-track translation is degenerate, its information ~0, and the
    update leaves it at the prediction; with pillars nothing is degenerate."""
    out = {}
    for name, scene in (("plain", plain), ("pillars", pillars)):
        T0, T1 = pose(), pose(0.3, 0.1, 1.55, 2.0)
        fe = LidarFrontend(LidarConfig())
        r0 = fe.process(vlp16_scan(scene, _still(T0)), _still(T0))
        fe.add_keyframe(r0, T0)
        T_pred = pose(0.3, 0.0, 1.5, 2.0)                              # along-track already right
        out[name] = (fe.process(vlp16_scan(scene, _still(T1)), _still(T_pred)), T1, T_pred)
    r, T1, T_pred = out["plain"]
    h = r.health
    assert h.n_degenerate >= 1
    d = np.array(h.degenerate_dirs)
    assert np.max(np.abs(d[:, 3])) > 0.95                              # body x = the roadway axis
    info = r.proposal.information
    v = d[np.argmax(np.abs(d[:, 3]))]
    assert v @ info @ v < 1e-6 * np.trace(info)                        # no fake certainty along it
    assert info[4, 4] > 1e3 and info[5, 5] > 1e3                             # lateral/vertical are certain
    dt = invert_T(T1) @ r.proposal.T_world_imu
    assert abs(dt[1, 3]) < 0.02 and abs(dt[2, 3]) < 0.02               # observable directions corrected
    assert abs(r.proposal.T_world_imu[0, 3] - T_pred[0, 3]) < 0.04     # degenerate one kept at prediction
    rp = out["pillars"][0].health
    assert rp.n_degenerate == 0
    assert min(rp.eigenvalues) > 1.5 * LidarConfig().degeneracy_threshold
    assert min(h.eigenvalues) < 0.5 * min(rp.eigenvalues)


def test_correspondence_jacobian_matches_finite_differences(pillars):
    T0, T1 = pose(), pose(0.1, 0.05, 1.5, 1.0)
    fe = LidarFrontend(LidarConfig())
    fe.add_keyframe(fe.process(vlp16_scan(pillars, _still(T0)), _still(T0)), T0)
    c = fe.process(vlp16_scan(pillars, _still(T1)), _still(T1)).correspondences
    assert len(c) > 300 and set(np.unique(c.kind)) == {0, 1}
    assert np.allclose(np.linalg.norm(c.n_world, axis=1), 1.0)
    assert np.all((c.w > 0) & (c.w <= 1))
    J = c.jacobian(T1)
    eps = 1e-6
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = eps
        Tp = T1 @ gtsam.Pose3.Expmap(dx).matrix()                     # right perturbation, [omega, v]
        num = (c.residuals(Tp) - c.residuals(T1)) / eps
        assert np.allclose(num, J[:, k], atol=1e-4)


def test_bad_input_empty_scan_and_missing_time():
    fe = LidarFrontend(LidarConfig())
    empty = LidarScan(1.0, np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    r = fe.process(empty, None)
    assert r.health.status == "empty scan" and not r.proposal.ok
    assert np.all(r.proposal.information == 0)
    scene = roadway_scene(pillars=True)
    s = vlp16_scan(scene, _still(pose()))
    no_time = dataclasses.replace(s, t_offset=None)
    r = fe.process(no_time, _still(pose()))
    assert not r.health.deskewed and "not deskewed" in r.health.warning
    assert r.health.t_end == s.stamp and r.health.edge_features > 0
    r = fe.process(s, None)
    assert not r.health.deskewed and "no pose prediction" in r.health.warning
    nan_pred = fe.process(s, lambda t: np.full((len(t), 4, 4), np.nan))   # a predictor not yet initialised
    assert "non-finite" in nan_pred.health.warning and np.isfinite(nan_pred.features_imu["points"]).all()
    far = LidarScan(0.0, np.full((10, 3), 500.0, np.float32), np.zeros(10, np.float32))
    assert fe.process(far, None).health.status == "empty scan"      # everything beyond max_range
