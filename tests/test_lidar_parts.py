"""Small pieces of the LiDAR front end with exact answers: 3x3 PCA, voxel grid, degeneracy algebra,
range image, pose interpolation, the bench's BALM pose reader."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.frontends.lidar.degeneracy import analyse
from lvio.frontends.lidar.deskew import interpolate_poses
from lvio.frontends.lidar.pca import eigvalsh3, eigvec3, line_fits, plane_fits
from lvio.frontends.lidar.range_image import project
from lvio.frontends.lidar.voxel import voxel_downsample
from scipy.spatial.transform import Rotation


def test_closed_form_eigen_matches_lapack():
    rng = np.random.default_rng(0)
    R = Rotation.random(500, random_state=1).as_matrix()
    lam_true = np.sort(rng.uniform(0, 2, (500, 3)), axis=1)
    lam_true[:50, 1] = lam_true[:50, 0]                       # repeated eigenvalues (lines)
    A = np.einsum("nij,nj,nkj->nik", R, lam_true, R)
    lam = eigvalsh3(A)
    assert np.allclose(lam, np.linalg.eigvalsh(A), atol=1e-9)
    w, V = np.linalg.eigh(A)
    v_max = eigvec3(A, lam[:, 2])
    assert np.allclose(np.abs(np.einsum("ij,ij->i", v_max, V[:, :, 2])), 1.0, atol=1e-6)
    v_min = eigvec3(A[50:], lam[50:, 0])
    assert np.allclose(np.abs(np.einsum("ij,ij->i", v_min, V[50:, :, 0])), 1.0, atol=1e-6)


def test_plane_and_line_fits_accept_and_reject():
    rng = np.random.default_rng(2)
    plane = np.concatenate([rng.uniform(-0.5, 0.5, (100, 5, 2)), np.full((100, 5, 1), 2.0)], axis=2)
    n, d, ok = plane_fits(plane, 0.2)
    assert ok.all() and np.allclose(np.abs(n[:, 2]), 1) and np.allclose(np.abs(d), 2.0)
    corner = np.array([[[0, 0, 0], [0.5, 0.3, 0], [0.2, -0.4, 0], [0.6, 0, 0.6], [0.6, 0.2, 1.0]]], float)
    assert not plane_fits(corner, 0.2)[2].any()               # floor + wall: not one plane
    line = np.zeros((10, 5, 3))
    line[..., 0] = np.linspace(0, 1, 5)
    line[..., 1] = rng.normal(0, 0.005, (10, 5))
    u, x0, ok = line_fits(line, 10.0)
    assert ok.all() and np.allclose(np.abs(u[:, 0]), 1, atol=1e-3)
    square = np.array([[[0, 0, 2], [1, 0, 2], [0, 1, 2], [1, 1, 2], [0.5, 0.5, 2]]], float)
    assert not line_fits(square, 10.0)[2].any()


def test_voxel_downsample():
    pts = np.array([[0.01, 0.01, 0.01], [0.09, 0.09, 0.09], [0.51, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.1)
    assert len(out) == 3
    assert np.allclose(out[np.argsort(out[:, 0])][1], [0.05, 0.05, 0.05])       # centroid
    near = voxel_downsample(pts, 0.1, mode="nearest")
    assert len(near) == 3 and all((np.abs(pts - p).sum(1) < 1e-12).any() for p in near)   # real samples
    assert voxel_downsample(pts, 0.0) is pts


def test_degeneracy_is_scale_free_and_projects_out_weak_direction():
    rng = np.random.default_rng(3)
    # normals only in y and z: translation along x unconstrained, rotations constrained by lever arms
    n = np.zeros((400, 3))
    n[:200, 1], n[200:, 2] = 1.0, 1.0
    p = rng.uniform(-5, 5, (400, 3))
    J = np.hstack([np.cross(p, n), n])
    H = J.T @ J
    d1 = analyse(H, 400.0, 5.0, 0.01)
    d2 = analyse(4 * H, 1600.0, 5.0, 0.01)                     # 4x the points: same normalised eigenvalues
    assert np.allclose(d1.eigenvalues, d2.eigenvalues)
    assert d1.n_degenerate == 1
    v = d1.directions()[0]
    assert abs(v[3]) > 0.999
    dx = np.array([0.01, 0.02, -0.01, 0.3, 0.1, -0.2])
    assert abs(d1.project(dx)[3]) < 1e-9 and np.allclose(d1.project(dx)[4:], dx[4:], atol=1e-6)
    info = d1.information(400.0, 0.05, 500.0)
    assert abs(v @ info @ v) < 1e-9 * np.trace(info)
    assert np.allclose(info, info.T) and np.linalg.eigvalsh(info).min() > -1e-6
    # soft threshold: a direction just above the threshold gets (lambda - threshold), not lambda
    e = d1.eigenvectors[:, 1] / d1._D
    assert e @ info @ e == pytest.approx((400 / 0.05**2) * (d1.eigenvalues[1] - 0.01), rel=1e-6)   # n_eff = 400
    soft = d1.information(400.0, 0.05, 500.0, soft=1.5)       # a wider soft band: lambda - 1.5 threshold
    assert e @ soft @ e == pytest.approx((400 / 0.05**2) * max(d1.eigenvalues[1] - 0.015, 0.0), rel=1e-6, abs=1e-6)


def test_range_image_nearest_point_wins():
    xyz = np.array([[5.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    ring = np.array([2, 2, 2])
    img = project(xyz, ring, 16, 1800)
    assert img.valid.sum() == 2
    row = img.range[2]
    assert np.isclose(row[np.isfinite(row)].min(), 3.0) and img.index[2][np.isfinite(row)].tolist().count(1) == 1


def test_pose_interpolation_is_se3():
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = Rotation.from_rotvec([0, 0, 0.4]).as_matrix()
    T1[:3, 3] = [1.0, 2.0, 0.0]
    T = interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), np.array([-1.0, 0.25, 0.5, 2.0]))
    assert np.allclose(T[0], T0) and np.allclose(T[3], T1)                    # clamped
    assert Rotation.from_matrix(T[1, :3, :3]).as_rotvec() == pytest.approx([0, 0, 0.1])
    assert np.allclose(T[2, :3, 3], [0.5, 1.0, 0.0])


def test_balm_pose_reader(shared):
    from lvio.frontends.lidar.bench import read_pose_matrices

    traj = read_pose_matrices(shared("lidar_scans", "balm_first10") / "alidarPose_first10.csv")
    assert len(traj) == 10 and np.all(np.diff(traj.t) > 0.4)
    assert np.allclose(np.linalg.norm(traj.q, axis=1), 1.0)
    assert traj.path_length < 0.1                              # the robot barely moves in these 4.5 s


def test_config_overrides_are_typed():
    from lvio.frontends.lidar import LidarConfig

    from lvio.config import load_config
    from lvio.errors import ConfigError

    cfg = load_config(LidarConfig, None, ["association=knn", "plane_voxel=0.3"])
    assert cfg.association == "knn" and cfg.plane_voxel == 0.3
    with pytest.raises(ConfigError, match="association"):
        load_config(LidarConfig, None, ["association=fast"])


def test_pure_translation_information_is_projected_out():
    # normals in y and z plus a weak set tilted into x with a lever arm: the degenerate eigenvector
    # mixes rotation into the x translation; the pure x axis must still carry no information
    rng = np.random.default_rng(4)
    n = np.zeros((600, 3))
    n[:300, 1], n[300:595, 2] = 1.0, 1.0
    n[595:] = [1.0, 0.0, 0.0]                                  # a few x-facing points, all on one rib:
    p = rng.uniform(-5, 5, (600, 3))
    p[595:, 1] = 5.0                                           # they constrain x - 5 yaw, not x alone
    J = np.hstack([np.cross(p, n), n])
    d = analyse(J.T @ J, 600.0, 5.0, 0.01)
    assert d.n_degenerate == 1
    t = d.directions()[0][3:]
    e = np.r_[0, 0, 0, t / np.linalg.norm(t)]                  # the degenerate direction's translation axis
    full = d.information(600.0, 0.05, 500.0)
    pure = d.information(600.0, 0.05, 500.0, pure_translation=0.7)
    assert e @ full @ e > 1.0                                  # eq. (5) alone leaves some along that axis
    assert abs(e @ pure @ e) < 1e-9 * np.trace(full)
    assert np.linalg.eigvalsh(pure).min() > -1e-6 * np.trace(full)
