"""lvio.tools.metrics: known answers on synthetic trajectories, and agreement with evo on real ones."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.datasets.trajectory import Trajectory, read_asl_csv, read_tum
from lvio.tools import metrics as M
from scipy.spatial.transform import Rotation

from lvio.errors import DataError


def _helix(n=400, dt=0.05, seed=0) -> Trajectory:
    """A smooth 3-D path with rotation about all axes (well conditioned for alignment)."""
    t = np.arange(n) * dt
    p = np.column_stack([np.cos(0.3 * t) * 3, np.sin(0.2 * t) * 2, 0.1 * t])
    rv = np.column_stack([0.05 * np.sin(t), 0.03 * np.cos(0.5 * t), 0.3 * t])
    return Trajectory(t, p, Rotation.from_rotvec(rv).as_quat(), "helix")


def _transform(traj: Trajectory, R: np.ndarray, t: np.ndarray, s: float = 1.0) -> Trajectory:
    """Left-multiply every pose by [R | t] and scale positions: p' = s R p + t, R' = R R_i."""
    return M.Alignment("x", s, R, t).apply(traj)


# ------------------------------------------------------------------- synthetic known answers


def test_rigid_offset_aligns_to_zero_error():
    gt = _helix()
    R = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    est = _transform(gt, R, np.array([5.0, -2.0, 0.7]))
    res = M.evaluate(gt, est, "se3", "nearest")
    assert res.ape["rmse"] < 1e-9 and res.ape_rot["max"] < 1e-6
    assert res.rpe["max"] < 1e-9
    assert np.allclose(res.alignment.R, R.T, atol=1e-9)
    assert res.alignment.scale == 1.0
    # without alignment the offset is the error
    raw = M.evaluate(gt, est, "none", "nearest")
    assert raw.ape["min"] > 0.1
    # RPE does not depend on a rigid world offset
    assert raw.rpe["max"] < 1e-9


def test_scaled_trajectory_needs_sim3_and_recovers_scale():
    gt = _helix()
    R = Rotation.from_rotvec([0.0, 0.4, -0.6]).as_matrix()
    est = _transform(gt, R, np.array([1.0, 2.0, 3.0]), s=0.37)
    se3 = M.evaluate(gt, est, "se3", "nearest")
    sim3 = M.evaluate(gt, est, "sim3", "nearest")
    assert se3.ape["rmse"] > 0.5
    assert sim3.ape["rmse"] < 1e-9
    assert sim3.alignment.scale == pytest.approx(1 / 0.37, rel=1e-9)


def test_origin_alignment_makes_first_pose_coincide():
    gt = _helix()
    est = _transform(gt, Rotation.from_rotvec([0, 0, 2.0]).as_matrix(), np.array([3.0, 0, 0]))
    res = M.evaluate(gt, est, "origin", "nearest")
    assert res.ape_errors[0] < 1e-12 and res.ape["max"] < 1e-9


def test_align_first_seconds_uses_only_that_window():
    gt = _helix(n=400)
    est = Trajectory(gt.t, gt.p.copy(), gt.q, "est")
    est.p[200:] += np.array([0.0, 0.0, 1.0])  # a jump after 10 s
    res = M.evaluate(gt, est, "se3", "nearest", align_first_s=9.0)
    assert res.alignment.n_used == 181
    assert res.ape_errors[:200].max() < 1e-9
    assert np.allclose(res.ape_errors[200:], 1.0)


def test_constant_translation_drift_gives_analytic_rpe():
    n, d = 300, np.array([0.003, -0.004, 0.0])  # |d| = 5 mm per frame
    t = np.arange(n) * 0.1
    gt = Trajectory(t, np.column_stack([t, 0 * t, 0 * t]), np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, gt.p + np.arange(n)[:, None] * d, gt.q)
    for k in (1, 7):
        res = M.evaluate(gt, est, "none", "nearest", rpe_delta=k, rpe_unit="frames")
        assert np.allclose(res.rpe_errors, k * 0.005, rtol=1e-9)
        assert res.rpe["n"] == len(range(0, n, k)) - 1
    # 1 m in metres mode = 10 frames of 0.1 m: 29 consecutive pairs of 50 mm
    res = M.evaluate(gt, est, "none", "nearest", rpe_delta=1.0, rpe_unit="m")
    assert res.rpe["n"] == 29 and np.allclose(res.rpe_errors, 10 * 0.005, rtol=1e-6)
    # 2 s = 20 frames; all pairs accept a j within 10 % of delta (evo's rule): 18..22 frames at the end
    res = M.evaluate(gt, est, "none", "nearest", rpe_delta=2.0, rpe_unit="s", rpe_all_pairs=True)
    k = res.rpe_j - res.rpe_i
    assert np.all(k[: n - 20] == 20) and np.all((k >= 18) & (k <= 22)) and res.rpe["n"] == n - 18
    assert np.allclose(res.rpe_errors, k * 0.005, rtol=1e-6)


def test_constant_rotation_drift_gives_analytic_rpe_angle():
    n, dz = 200, np.radians(0.05)
    t = np.arange(n) * 0.1
    yaw = 0.2 * t
    gt = Trajectory(t, np.column_stack([np.cos(t), np.sin(t), 0 * t]), Rotation.from_euler("z", yaw[:, None]).as_quat())
    est = Trajectory(t, gt.p, Rotation.from_euler("z", (yaw + np.arange(n) * dz)[:, None]).as_quat())
    res = M.evaluate(gt, est, "none", "nearest", rpe_delta=5)
    assert np.allclose(res.rpe_rot_errors, np.degrees(5 * dz), rtol=1e-6)


def test_kitti_relative_error_of_scale_error_is_exact():
    n = 1001  # 1 m per frame straight line, 1000 m
    t = np.arange(n, dtype=float)
    gt = Trajectory(t, np.column_stack([t, 0 * t, 0 * t]), np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, gt.p * 1.02, gt.q)
    k = M.kitti_relative_error(gt, est)
    # the devkit, written out: firsts every 10 frames, last = first frame with D > D[first] + L,
    # error |t_E| / L; here |t_E| = 0.02 (last - first) and last = first + L + 1
    errs = {L: [0.02 * (L + 1) / L for a in range(0, n, 10) if a + L + 1 < n] for L in range(100, 900, 100)}
    flat = [e for v in errs.values() for e in v]
    assert k["n_segments"] == len(flat)
    assert k["t_err_pct"] == pytest.approx(100 * np.mean(flat), rel=1e-9)
    assert k["r_err_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    assert k["per_length"][800.0]["n"] == len(errs[800])
    assert k["per_length"][100.0]["t_err_pct"] == pytest.approx(2.0 * 101 / 100, rel=1e-9)
    short = M.kitti_relative_error(gt.subset(slice(0, 50)), est.subset(slice(0, 50)))
    assert short["n_segments"] == 0 and np.isnan(short["t_err_pct"])


def test_interpolation_association_matches_analytic_motion():
    """Constant velocity and constant rotation rate: linear + slerp interpolation is exact."""
    tg = np.arange(0, 20, 0.01)
    v, w = np.array([0.5, -0.2, 0.1]), np.array([0.02, 0.01, 0.3])

    def pose(tt):
        return Trajectory(tt, tt[:, None] * v, Rotation.from_rotvec(tt[:, None] * w).as_quat())

    gt = pose(tg)
    te = np.sort(np.random.default_rng(1).uniform(-1, 21, 300))
    res = M.evaluate(gt, pose(te), "none", "interp")
    assert res.association["pairs"] == np.count_nonzero((te >= 0) & (te <= tg[-1]))
    assert res.ape["max"] < 1e-9 and res.ape_rot["max"] < 1e-6


def test_interpolation_respects_max_gap_and_offset():
    tg = np.concatenate([np.arange(0, 5, 0.01), np.arange(7, 10, 0.01)])  # 2 s hole
    gt = Trajectory(tg, np.column_stack([tg, 0 * tg, 0 * tg]), np.tile([0, 0, 0, 1.0], (len(tg), 1)))
    te = np.arange(0.005, 9.9, 0.1)
    est = Trajectory(te, np.column_stack([te, 0 * te, 0 * te]), np.tile([0, 0, 0, 1.0], (len(te), 1)))
    a = M.associate(gt, est, "interp", max_gap=0.1)
    assert not np.any((a.est.t > 5) & (a.est.t < 7))
    assert len(M.associate(gt, est, "interp", max_gap=3.0).est) == len(te)
    # an estimate running 0.25 s late: offset -0.25 re-syncs it (positions are x = t)
    late = Trajectory(te + 0.25, est.p, est.q)
    res = M.evaluate(gt, late, "none", "interp", offset=-0.25, max_gap=0.1)
    assert res.ape["max"] < 1e-9


def test_statistics_values():
    s = M.statistics(np.array([3.0, 4.0, 0.0, 1.0]))
    assert s == {"rmse": pytest.approx(np.sqrt(26 / 4)), "mean": 2.0, "median": 2.0, "std": pytest.approx(np.std([3, 4, 0, 1])),
                 "min": 0.0, "max": 4.0, "sse": 26.0, "n": 4}
    with pytest.raises(DataError, match="no errors"):
        M.statistics(np.array([]))


def test_result_json_has_documented_keys():
    gt = _helix(100)
    res = M.evaluate(gt, _transform(gt, np.eye(3), np.ones(3)), "se3")
    import json

    d = json.loads(res.to_json(errors=True))
    assert set(M.STAT_KEYS) <= set(d["ape"]) and set(M.STAT_KEYS) <= set(d["rpe"])
    assert set(d["alignment"]) >= {"type", "scale", "rotation", "translation"}
    assert len(d["errors"]["ape"]) == d["ape"]["n"]


# --------------------------------------------------------------------------------- errors


def test_empty_overlap_is_a_clear_error():
    gt = _helix(100)
    late = Trajectory(gt.t + 1000.0, gt.p, gt.q, "late")
    with pytest.raises(DataError, match="no timestamps match within 0.01 s"):
        M.evaluate(gt, late, assoc="nearest")
    with pytest.raises(DataError, match="no estimate pose inside the ground truth"):
        M.evaluate(gt, late, assoc="interp")
    with pytest.raises(DataError, match="empty"):
        M.evaluate(gt, Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))))


def test_degenerate_inputs_are_clear_errors():
    gt = _helix(100)
    with pytest.raises(DataError, match="at least 3"):
        M.evaluate(gt.subset(slice(0, 2)), gt.subset(slice(0, 2)), "se3", "nearest")
    n = 50
    line = Trajectory(np.arange(n), np.zeros((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)))
    with pytest.raises(DataError, match="collinear or static"):
        M.evaluate(line, line, "se3", "nearest")
    with pytest.raises(DataError, match="no pose pairs"):
        M.evaluate(gt, gt, "se3", "nearest", rpe_delta=1000.0, rpe_unit="m")
    with pytest.raises(DataError, match="unknown alignment"):
        M.evaluate(gt, gt, "affine")
    with pytest.raises(DataError, match="integer"):
        M.rpe_pairs(gt, 1.5, "frames")


# ------------------------------------------------------------------- evo, piece by piece


def test_nearest_indices_reproduce_evo_including_ties():
    from evo.core.sync import matching_time_indices

    rng = np.random.default_rng(3)
    t_long = np.sort(np.round(rng.uniform(0, 10, 500), 2))
    t_long = np.unique(t_long)
    t_short = np.round(rng.uniform(-0.5, 10.5, 200), 3)  # rounded: many exact ties
    t_short = np.sort(np.concatenate([t_short, (t_long[:-1:7] + t_long[1::7]) / 2]))
    for md in (0.001, 0.005, 0.02):
        ei, ej = matching_time_indices(t_short, t_long, md)
        i, j = M.nearest_indices(t_short, t_long, md)
        assert list(i) == ei and list(j) == ej


def test_umeyama_matches_evo():
    from evo.core.geometry import umeyama_alignment

    rng = np.random.default_rng(4)
    x = rng.normal(size=(100, 3))
    y = 2.5 * x @ Rotation.random(random_state=5).as_matrix().T + [1, 2, 3] + rng.normal(0, 0.01, (100, 3))
    for scale in (False, True):
        R, t, c = M.umeyama(x, y, scale)
        Re, te, ce = umeyama_alignment(x.T, y.T, scale)
        assert np.allclose(R, Re, atol=1e-12) and np.allclose(t, te, atol=1e-12) and c == pytest.approx(ce, rel=1e-12)


@pytest.mark.parametrize("unit,delta,all_pairs", [("frames", 3, False), ("frames", 3, True), ("m", 0.5, False),
                                                 ("m", 0.5, True), ("m", 2.0, True)])
def test_rpe_pairs_match_evo(unit, delta, all_pairs):
    from evo.core import metrics

    rng = np.random.default_rng(6)
    n = 600
    step = rng.uniform(0, 0.05, (n, 3)) * (rng.uniform(size=(n, 1)) > 0.2)  # with standstills
    tr = Trajectory(np.arange(n) * 0.1, np.cumsum(step, axis=0), np.tile([0, 0, 0, 1.0], (n, 1)))
    ev = metrics.id_pairs_from_delta(list(tr.matrices()), delta, {"frames": metrics.Unit.frames, "m": metrics.Unit.meters}[unit],
                                     all_pairs=all_pairs)
    i, j = M.rpe_pairs(tr, delta, unit, all_pairs)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == ev


# ---------------------------------------------------------- evo on the real trajectories

REAL = [("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "sim3"),
        ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3"),
        ("V102_groundtruth.csv", "V102.txt", "se3")]


def _rel(a: dict, b: dict) -> float:
    return max(abs(a[k] - b[k]) / max(abs(b[k]), 1e-300) for k in ("rmse", "mean", "median", "std", "min", "max", "sse"))


@pytest.mark.parametrize("gt_name,est_name,align", REAL)
def test_real_trajectories_agree_with_evo(shared, gt_name, est_name, align):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    g, e = shared("trajectories", gt_name), shared("trajectories", est_name)
    ref = file_interface.read_euroc_csv_trajectory(str(g)) if g.suffix == ".csv" else file_interface.read_tum_trajectory_file(str(g))
    est = file_interface.read_tum_trajectory_file(str(e))
    gt_l = read_asl_csv(g) if g.suffix == ".csv" else read_tum(g)
    est_l = read_tum(e, duplicates="keep")  # V102.txt repeats 4 timestamps; evo keeps them
    r, s = sync.associate_trajectories(ref, est, max_diff=0.01)
    _, _, scale_evo = s.align(r, correct_scale=(align == "sim3"))
    for unit, delta, allp in (("frames", 1, False), ("m", 0.1, True)):
        res = M.evaluate(gt_l, est_l, align, "nearest", rpe_delta=delta, rpe_unit=unit, rpe_all_pairs=allp)
        ev = {}
        for key, rel in (("ape", metrics.PoseRelation.translation_part), ("ape_rot", metrics.PoseRelation.rotation_angle_deg),
                         ("ape_full", metrics.PoseRelation.full_transformation)):
            m = metrics.APE(rel)
            m.process_data((r, s))
            ev[key] = m.get_all_statistics()
        eu = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
        for key, rel in (("rpe", metrics.PoseRelation.translation_part), ("rpe_rot", metrics.PoseRelation.rotation_angle_deg),
                         ("rpe_full", metrics.PoseRelation.full_transformation)):
            m = metrics.RPE(rel, delta, eu, all_pairs=allp)
            m.process_data((r, s))
            ev[key] = m.get_all_statistics()
            assert getattr(res, key)["n"] == len(m.error)
        assert res.ape["n"] == r.num_poses
        for key in ev:
            assert _rel(getattr(res, key), ev[key]) < 1e-6, key
    assert res.alignment.scale == pytest.approx(scale_evo, rel=1e-9)


def test_interpolation_matches_evo_on_real_ground_truth(shared):
    from evo.tools import file_interface

    g = shared("trajectories", "freiburg1_xyz-groundtruth.txt")
    te = read_tum(shared("trajectories", "freiburg1_xyz-rgbdslam.txt")).t
    gt = read_tum(g)
    te = te[(te >= gt.t[0]) & (te <= gt.t[-1])]
    ev = file_interface.read_tum_trajectory_file(str(g)).interpolate(te)
    mine = M.interpolate(gt, te)
    assert np.allclose(mine.p, ev.positions_xyz, atol=1e-12)
    dq = np.abs(np.sum(mine.q * ev.orientations_quat_wxyz[:, [1, 2, 3, 0]], axis=1))
    assert np.all(dq > 1 - 1e-12)


@pytest.mark.parametrize("n_gt,n_est", [(300, 120), (120, 300), (200, 200)])
def test_nearest_association_matches_evo_whichever_is_longer(n_gt, n_est):
    from evo.core import sync
    from evo.core.trajectory import PoseTrajectory3D

    rng = np.random.default_rng(n_gt + n_est)
    tg = np.sort(rng.uniform(0, 10, n_gt))
    te = np.sort(rng.uniform(0, 10, n_est))
    gt = Trajectory(tg, rng.normal(size=(n_gt, 3)), Rotation.random(n_gt, random_state=1).as_quat())
    est = Trajectory(te, rng.normal(size=(n_est, 3)), Rotation.random(n_est, random_state=2).as_quat())
    r, e = sync.associate_trajectories(PoseTrajectory3D(gt.p, gt.q[:, [3, 0, 1, 2]], gt.t),
                                       PoseTrajectory3D(est.p, est.q[:, [3, 0, 1, 2]], est.t), max_diff=0.02)
    a = M.associate(gt, est, "nearest", max_diff=0.02)
    assert np.array_equal(a.gt.t, r.timestamps) and np.array_equal(a.est.t, e.timestamps)
    assert np.allclose(a.gt.p, r.positions_xyz) and np.allclose(a.est.p, e.positions_xyz)


def test_interpolation_with_repeated_stamps_stays_finite():
    t = np.array([0.0, 1.0, 2.0, 2.0])
    tr = Trajectory(t, np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2.5, 0, 0]]), np.tile([0, 0, 0, 1.0], (4, 1)))
    got = M.interpolate(tr, np.array([0.5, 2.0]))
    assert np.all(np.isfinite(got.p)) and got.p[0, 0] == pytest.approx(0.5) and got.p[1, 0] in (2.0, 2.5)
