"""Simulator scene checks (issue 3): named segments on the roadway preset (degenerate shotcrete
stretch, dust, stop), and the camera (brightness per segment, corners, distortion model)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from lvio.datasets.sim import make_sim, sim_config
from lvio.datasets.sim.dataset import SimDataset
from lvio.datasets.sim.preview import sample_times
from lvio.datasets.sim.writer import segment_time


@pytest.fixture(scope="module")
def roadway():
    return make_sim("roadway", camera=False)


def _axis_information(ds, k):
    """a^T (sum n n^T) a: point-to-plane information of scan k along the roadway axis a."""
    from lvio._open3d import o3d

    scan = ds.scan(k)
    T = ds.pose_at(scan.stamp + scan.t_offset.astype(float)) @ ds.calibration.T_imu_lidar
    pw = np.einsum("nij,nj->ni", T[:, :3, :3], scan.xyz.astype(float)) + T[:, :3, 3]
    ans = ds.scene.raycaster.compute_closest_points(o3d.core.Tensor(pw.astype(np.float32)))
    n = ans["primitive_normals"].numpy().astype(float)
    s = ds.trajectory.speed.s(np.array([k * ds.lidar.period]))
    _, tan, _, _ = ds.scene.centreline.at(s)
    H = n.T @ n
    return float(tan[0] @ H @ tan[0]), np.linalg.eigvalsh(H)


def test_roadway_has_every_named_segment(roadway):
    kinds = {g.kind for g in roadway.scene.segments}
    assert {"smooth", "dark", "dust", "stop", "curve", "arch_sets", "straps"} <= kinds
    assert roadway.scene.centreline.length >= 300
    smooth = roadway.scene.segments_of("smooth")[0]
    assert smooth.s1 - smooth.s0 >= 40 and roadway.scene.segments_of("dark")[0].s1 - roadway.scene.segments_of("dark")[0].s0 >= 20
    # Slopes within +-6 deg, curves of 10-40 m radius.
    assert np.degrees(np.abs(roadway.scene.centreline.grade)).max() <= 6.0
    curv = np.abs(np.gradient(roadway.scene.centreline.heading, roadway.scene.centreline.s))
    assert 1 / 40 <= curv.max() <= 1 / 10
    # Speed 0.5-1.5 m/s and the stop lasts a few seconds inside the stop segment.
    v = np.linalg.norm(roadway.imu.v, axis=1)
    assert 1.0 <= v.max() <= 1.5
    stop = roadway.scene.segments_of("stop")[0]
    mids = [(a, b) for a, b in roadway.trajectory.speed.stops
            if stop.s0 < roadway.trajectory.speed.s(np.array([a]))[0] < stop.s1]
    assert mids and mids[0][1] - mids[0][0] >= 3.0
    a, b = mids[0]
    still = (roadway.imu.t > a + 0.01) & (roadway.imu.t < b - 0.01)
    assert v[still].max() < 1e-9


def test_smooth_stretch_is_degenerate_along_the_axis(roadway):
    """Along-axis point-to-plane information >= 100x smaller mid-shotcrete than among arches."""
    t_smooth = segment_time(roadway, "smooth", 0.5)
    info_smooth, eig_smooth = _axis_information(roadway, int(round(t_smooth * 10)))
    arches = []
    for frac in (0.3, 0.6):
        info, eig = _axis_information(roadway, int(round(segment_time(roadway, "arch_sets", frac) * 10)))
        arches.append(info)
        assert eig[0] > 1000  # well constrained in every direction among the arches
    assert min(arches) >= 100 * info_smooth, (arches, info_smooth)
    # It is the smallest direction there (the other directions stay well constrained).
    assert eig_smooth[0] <= info_smooth * 1.01 and eig_smooth[1] > 50 * eig_smooth[0]
    assert roadway.scan(int(round(t_smooth * 10))).meta["n_mesh"] == 0  # no wire mesh on the shotcrete


def _time_at(ds, s_target):
    t = np.arange(0.0, ds.duration, 0.05)
    return float(t[int(np.argmin(np.abs(ds.trajectory.speed.s(t) - s_target)))])


def test_junction_is_a_real_opening(roadway):
    """The branch's mouth is an opening in the main rib: the robot drives past it among arch sets,
    noiseless returns lie on the mesh and some come from deep inside the branch, no ray escapes."""
    from lvio.datasets.sim.lidar import LidarSim
    from lvio.datasets.sim.writer import WriteReport, build_manifest

    sc = roadway.scene
    (g,) = [g for g in sc.segments if g.kind == "junction"]
    (br,) = sc.branches
    assert g.name == "junction" and 15.0 <= br.length <= 25.0 and g.s1 - g.s0 > roadway.config.roadway.width
    assert any(a.s0 <= g.s0 and g.s1 <= a.s1 for a in sc.segments_of("arch_sets"))
    assert all(g.s1 < o.s0 or g.s0 > o.s1 for o in sc.segments_of("smooth") + sc.segments_of("dark"))
    s_path = roadway.trajectory.speed.s(roadway.imu.t)
    assert s_path.min() < g.s0 - 5 and s_path.max() > g.s1 + 5
    half = roadway.config.roadway.width / 2
    alpha = np.radians(roadway.config.roadway.junction.angle_deg)
    u_deep = half * (1 + abs(np.cos(alpha))) / np.sin(alpha) + 1.0  # beyond both corners of the mouth
    lid = LidarSim(sc, roadway.trajectory, roadway.calibration.T_imu_lidar, roadway.config.lidar, 0, noiseless=True)
    deep = 0
    for s_at in (g.s0 - 2.0, 0.5 * (g.s0 + g.s1), g.s1):
        k = int(round(_time_at(roadway, s_at) * 10))
        o, d = lid.world_rays(k * lid.period)
        assert (sc.cast(o, d)[1] >= 0).all()  # every ray of the sweep meets the mesh
        scan = lid.scan(k)
        T = roadway.pose_at(scan.stamp + scan.t_offset.astype(float)) @ roadway.calibration.T_imu_lidar
        pw = np.einsum("nij,nj->ni", T[:, :3, :3], scan.xyz.astype(float)) + T[:, :3, 3]
        assert sc.distance(pw).max() < 1e-3
        deep += int((((pw - br.origin) @ br.direction) > u_deep).sum())
    assert deep > 500, deep
    # Dense ray fans from inside the mouth, low over the floors and up under the roofs: nothing escapes.
    rng = np.random.default_rng(0)
    for u, v, z in ((0.5, 0.0, 0.3), (2.5, 1.6, 0.05), (2.5, -1.6, 0.05), (3.0, 0.0, 3.0), (6.0, 1.0, 1.0),
                    (br.length - 1.0, 0.0, 1.5)):
        p = br.origin + u * br.direction + v * br.lateral + np.array([0.0, 0.0, z])
        d = rng.normal(size=(50_000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        assert (sc.cast(np.tile(p, (len(d), 1)), d)[1] >= 0).all(), (u, v, z)
    man = build_manifest(roadway, WriteReport("x"))
    assert {"name": "junction", "kind": "junction", "s0": g.s0, "s1": g.s1} in man["segments"]
    assert man["branches"][0]["length_m"] == br.length
    assert "junction" in sample_times(roadway)  # preview.png shows a view of it


def test_junction_can_be_switched_off(roadway):
    from lvio.datasets.sim.roadway import build_scene

    cfg = sim_config("roadway", camera=False, overrides=["roadway.junction.enabled=false"]).roadway
    off = build_scene(cfg, 0)
    assert not off.branches and not off.segments_of("junction")
    # The main lining (the first vertices) is the same away from the junction.
    from lvio.datasets.sim.roadway import section_profile

    n = (int(np.floor(off.centreline.length / cfg.ds + 1e-9)) + 1) * len(section_profile(cfg)[0])
    va, vb = roadway.scene.vertices[:n], off.vertices[:n]
    far = np.linalg.norm(vb[:, :2] - roadway.scene.branches[0].origin[:2], axis=1) > 8.0
    assert far.mean() > 0.9
    np.testing.assert_array_equal(va[far], vb[far])
    assert not np.array_equal(va[~far], vb[~far])  # the mouth: level floor


def test_dust_gives_spurious_short_returns(roadway):
    k_dust = int(round(segment_time(roadway, "dust", 0.5) * 10))
    k_clear = int(round(segment_time(roadway, "smooth", 0.5) * 10))
    dusty, clear = roadway.scan(k_dust), roadway.scan(k_clear)
    assert dusty.meta["n_dust"] > 10 and clear.meta["n_dust"] == 0
    # Dust returns are weak.
    assert np.percentile(dusty.intensity[np.linalg.norm(dusty.xyz, axis=1) < 4], 5) < 6


@pytest.fixture(scope="module")
def lit_dark():
    cfg = sim_config("tiny", camera=(320, 180, 10.0))
    cfg.roadway.pieces[1].dark = True  # headlights fail in the curve
    cfg.roadway.lamp_spacing = 0.0  # and no mine lamps anywhere: only the near-zero ambient is left
    return SimDataset(cfg)


def test_camera_brightness_per_segment_and_corners(lit_dark):
    ds = lit_dark
    cam = ds.camera
    lit = cam.render(1.0, 1)  # static start, headlights on, arch sets
    dark = cam.render(segment_time(ds, "dark", 0.6), 2)
    assert lit.encoding == "bgr8" and lit.array.shape == (180, 320, 3) and lit.array.dtype == np.uint8
    assert 25 < lit.array.mean() < 140
    assert dark.array.mean() < 12  # "well below 20/255"
    assert cam.info[2].exposure == ds.config.camera.exposure_max and cam.info[2].gain == ds.config.camera.gain_max
    # Trackable corners: GFTT corners of the lit frame are found again (PyrLK, < 0.5 px) in a second
    # exposure of the same instant (new sensor noise); in the dark frame most are not.
    def tracked(t, keys):
        a, b = (cv2.cvtColor(cam.render(t, k).array, cv2.COLOR_BGR2GRAY) for k in keys)
        pts = cv2.goodFeaturesToTrack(a, 300, 0.01, 7)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(15, 15), maxLevel=2)
        err = np.linalg.norm((nxt - pts).reshape(-1, 2), axis=1)
        return int(((st.ravel() == 1) & (err < 0.5)).sum())

    n_lit = tracked(1.0, (11, 12))
    n_dark = tracked(segment_time(ds, "dark", 0.6), (13, 14))
    assert n_lit >= 100 and n_dark < 0.5 * n_lit, (n_lit, n_dark)
    # Noise: two renders of the same instant differ by sensor noise only.
    again = cam.render(1.0, 7)
    diff = lit.array.astype(float) - again.array.astype(float)
    assert 0.3 < diff.std() < 8 and abs(diff.mean()) < 0.5


def test_camera_backlit_lamp_saturates_with_glare():
    from lvio.calibration import invert_T, transform_points

    ds = make_sim("tiny", camera=(320, 180, 10.0))
    t = sample_times(ds)["back-lit"]
    img = ds.camera.render(t, 3)
    info = ds.camera.info[3]
    assert info.lamps_visible >= 1 and info.saturated > 5e-3
    # The lamp projects (through the calibration) onto saturated pixels inside a bright glare halo.
    T_cam_world = invert_T(ds.pose_at(t)[0] @ ds.calibration.T_imu_cam)
    pcs = transform_points(T_cam_world, np.array([lp.position for lp in ds.scene.lamps]))
    ahead = pcs[pcs[:, 2] > 0]
    pc = ahead[np.argmin(ahead[:, 2])][None]  # nearest lamp in front of the camera
    u, v = ds.calibration.camera.project(pc)[0]
    gray = cv2.cvtColor(img.array, cv2.COLOR_BGR2GRAY).astype(float)
    yy, xx = np.mgrid[0:180, 0:320]
    r = np.hypot(xx - u, yy - v)
    assert gray[r < 3].max() == 255
    assert gray[(r > 6) & (r < 15)].mean() > 1.5 * gray.mean()
    # Auto exposure reacts: shorter than for the same place without the lamp in view.
    assert info.exposure < ds.config.camera.exposure_max


def test_camera_rays_match_the_calibration_model(lit_dark):
    """Pixel rays of the renderer agree with CameraModel.project (radtan + intrinsics)."""
    cam, model = lit_dark.camera, lit_dark.calibration.camera
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1, 1, 200), rng.uniform(2, 8, 200)])
    uv = model.project(p)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < model.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < model.height - 2)
    u, v = uv[inside].T
    iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
    d = cam.dirs_cam.reshape(model.height, model.width, 3)
    fu, fv = (u - iu)[:, None], (v - iv)[:, None]
    ray = (d[iv, iu] * (1 - fu) * (1 - fv) + d[iv, iu + 1] * fu * (1 - fv) + d[iv + 1, iu] * (1 - fu) * fv
           + d[iv + 1, iu + 1] * fu * fv)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    want = p[inside] / np.linalg.norm(p[inside], axis=1, keepdims=True)
    ang_px = np.degrees(np.arccos(np.clip((ray * want).sum(1), -1, 1))) / np.degrees(np.arctan(1 / model.fx))
    assert ang_px.max() < 0.05
    assert abs(model.D[0]) > 0.01  # distortion really is on


def test_corridor_preset_geometry():
    from lvio.datasets.sim import materials as mt

    ds = make_sim("corridor", camera=False, overrides=["lidar.noiseless=true"])
    assert 55 <= ds.scene.centreline.length <= 70
    assert (ds.scene.material == mt.MAT["door"]).sum() > 0
    # Recesses (niches) 0.5 m deep, alternating sides, midway between doors: cast sideways at 1 m height.
    c, _, lat, up = ds.scene.centreline.at(np.array([8.0, 8.0, 24.0, 24.0, 12.0, 12.0]))
    d = lat * np.array([-1, 1, 1, -1, 1, -1])[:, None]
    t, _, _ = ds.scene.cast(c + 1.0 * up, d)
    np.testing.assert_allclose(t[[0, 2]], 1.5, atol=0.02)  # into the niche
    np.testing.assert_allclose(t[[1, 3]], 1.0, atol=0.02)  # plain wall opposite
    assert t[4:].min() < 0.99 and t[4:].max() == pytest.approx(1.0, abs=0.02)  # a door leaf, proud of one wall
    assert any(b - a >= 3.0 - 1e-9 for a, b in ds.trajectory.speed.stops[1:-1])
    # A scan in the first hall: near-horizontal points lie on two flat walls 2.0 m apart.
    tt = np.arange(0.0, 30.0, 0.1)
    scan = ds.scan(int(np.argmin(np.abs(ds.trajectory.speed.s(tt) - 15.5))))  # between the niches at 8 and 24 m
    T = ds.pose_at(scan.stamp + scan.t_offset.astype(float)) @ ds.calibration.T_imu_lidar
    pw = np.einsum("nij,nj->ni", T[:, :3, :3], scan.xyz.astype(float)) + T[:, :3, 3]
    sel = (np.abs(pw[:, 2] - 1.2) < 0.3) & (pw[:, 0] > 13.0) & (pw[:, 0] < 18.0)
    y = pw[sel, 1]
    assert np.percentile(y, 99) - np.percentile(y, 1) == pytest.approx(2.0, abs=0.1)


def test_dust_hazes_the_image():
    ds = make_sim("roadway", camera=(160, 90, 5.0))
    lit = cv2.cvtColor(ds.camera.render(segment_time(ds, "arch_sets", 0.5), 1).array, cv2.COLOR_BGR2GRAY)
    dust = cv2.cvtColor(ds.camera.render(segment_time(ds, "dust", 0.5), 2).array, cv2.COLOR_BGR2GRAY)
    contrast = [float(np.std(g) / max(np.mean(g), 1)) for g in (lit, dust)]
    assert contrast[1] < 0.6 * contrast[0], contrast


def test_adaptive_gbuffer_matches_a_ray_per_pixel():
    """The adaptive G-buffer (rays on every 2nd row/column; a pixel between two samples on the same
    triangle takes the exact ray/plane hit) equals one ray per render pixel, with far fewer rays."""
    ds = make_sim("tiny", camera=(1280, 720, 30.0))  # shaded at 640x360
    cam = ds.camera
    assert cam.render_shape == (360, 640)
    for t in (1.0, 8.0, 12.0):
        T_wc = ds.pose_at(t)[0] @ ds.calibration.T_imu_cam
        th, prim, nrm, D, rays = cam.gbuffer(T_wc)
        t_all, p_all, n_all = cam._cast(T_wc[:3, 3].astype(np.float32), D)
        same = prim == p_all
        assert same.mean() > 0.998, same.mean()
        hit = same & (p_all >= 0)
        np.testing.assert_allclose(th[hit], t_all[hit], rtol=1e-4)
        np.testing.assert_allclose(nrm[hit], n_all[hit], atol=1e-5)
        assert (np.abs(th - t_all) > 0.05 * t_all).mean() < 1e-3  # depth wrong only on sub-sample slivers
        assert rays < 0.5 * len(prim)
