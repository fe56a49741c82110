"""``lvio eval`` and ``lvio compare`` end to end (real trajectories; synthetic where a known answer helps)."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from lvio.datasets.trajectory import Trajectory, read_tum, write_tum
from lvio.tools.metrics import evaluate
from scipy.spatial.transform import Rotation

from lvio.cli import main


def _pair(tmp_path, scale=1.0):
    n = 300
    t = 100.0 + np.arange(n) * 0.05
    p = np.column_stack([np.cos(0.2 * t) * 4, np.sin(0.3 * t) * 3, 0.05 * t])
    q = Rotation.from_rotvec(np.column_stack([0.1 * np.sin(t), 0 * t, 0.2 * t])).as_quat()
    gt = Trajectory(t, p, q)
    R = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    est = Trajectory(t + 0.002, scale * p @ R.T + [1, 2, 3] + np.random.default_rng(0).normal(0, 0.01, (n, 3)),
                     (Rotation.from_matrix(R) * Rotation.from_quat(q)).as_quat())
    fg, fe = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_tum(gt, fg)
    write_tum(est, fe)
    return fg, fe


def test_eval_json_subprocess(shared):
    gt = shared("trajectories", "freiburg1_xyz-groundtruth.txt")
    est = shared("trajectories", "freiburg1_xyz-ORB_kf_mono.txt")
    out = subprocess.run([sys.executable, "-m", "lvio", "eval", str(gt), str(est), "--format", "orbslam", "--align", "sim3",
                          "--assoc", "nearest", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert set(d) >= {"ape", "rpe", "alignment"}
    assert set(d["ape"]) >= {"rmse", "mean", "median", "std", "min", "max", "sse", "n"}
    assert set(d["alignment"]) >= {"type", "scale", "rotation", "translation"}
    assert d["alignment"]["type"] == "sim3" and d["ape"]["n"] == 32
    assert d["frame"].startswith("camera")
    ref = evaluate(read_tum(gt), read_tum(est), "sim3", "nearest")
    assert d["ape"]["rmse"] == pytest.approx(ref.ape["rmse"], rel=1e-12)


def test_eval_summary_and_plots(tmp_path, capsys):
    fg, fe = _pair(tmp_path, scale=0.5)
    assert main(["eval", str(fg), str(fe), "--align", "sim3", "--rpe-delta", "1", "--rpe-unit", "m",
                 "--kitti-lengths", "2", "4", "--plot", str(tmp_path / "plots")]) == 0
    text = capsys.readouterr().out
    scale = float(re.search(r"alignment sim3: scale (\S+),", text).group(1))
    assert scale == pytest.approx(2.0, rel=1e-3) and "APE [m]" in text and "RPE [m]" in text
    for f in ("top_view.png", "ape_time.png", "ape_distance.png", "eval.json", "config.yaml"):
        assert (tmp_path / "plots" / f).stat().st_size > 0, f
    assert re.search(r"KITTI relative error: [0-9.]+ % translation, [0-9.]+ deg/100 m over \d+ segments of 2, 4 m", text)
    d = json.loads((tmp_path / "plots" / "eval.json").read_text())
    assert d["kitti"]["n_segments"] > 0 and set(d["kitti"]["per_length"]) == {"2.0", "4.0"}
    assert d["ape"]["rmse"] == pytest.approx(2 * 0.01 * np.sqrt(3), rel=0.15)  # 1 cm/axis noise, scaled x2 by Sim(3)


def test_eval_errors_are_one_line(tmp_path, capsys):
    fg, fe = _pair(tmp_path)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    assert main(["eval", str(fg), str(bad)]) == 1
    err = capsys.readouterr().err
    assert "cannot tell the trajectory format" in err and err.count("\n") == 1
    late = tmp_path / "late.txt"
    tr = read_tum(fe)
    tr.t = tr.t + 1e4
    write_tum(tr, late)
    assert main(["eval", str(fg), str(late), "--assoc", "nearest"]) == 1
    assert "no timestamps match" in capsys.readouterr().err


def test_eval_help_has_examples(capsys):
    for cmd in ("eval", "compare"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        assert "examples:" in capsys.readouterr().out


def test_compare_table_and_plots(shared, tmp_path, capsys):
    d = shared("trajectories")
    out = tmp_path / "cmp"
    rc = main(["compare", str(d / "freiburg1_xyz-groundtruth.txt"), str(d / "freiburg1_xyz-ORB_kf_mono.txt"),
               str(d / "freiburg1_xyz-rgbdslam.txt"), "-", "--names", "ORB-SLAM mono", "RGBD-SLAM", "lvio",
               "--align", "sim3", "se3", "se3", "--format", "orbslam", "tum", "tum", "--scene-name", "fr1_xyz",
               "--out", str(out)])
    assert rc == 0
    files = {p.name for p in out.iterdir()}
    assert {"table.md", "table.csv", "results.json", "config.yaml", "top_view_fr1_xyz.png", "ape_distance_fr1_xyz.png",
            "ape_time_fr1_xyz.png", "ape_box_fr1_xyz.png"} <= files
    rows = list(csv.reader((out / "table.csv").open()))
    assert rows[0] == ["system", "fr1_xyz RMSE [m]", "fr1_xyz STD [m]"]
    res = json.loads((out / "results.json").read_text())
    cells = {c["system"]: c for c in res["scenes"]["fr1_xyz"]}
    assert cells["lvio"]["error"] == "no result" and rows[3] == ["lvio", "n/a", "n/a"]
    # the table's numbers are evaluate()'s
    ref = evaluate(read_tum(d / "freiburg1_xyz-groundtruth.txt"), read_tum(d / "freiburg1_xyz-rgbdslam.txt"), "se3")
    assert float(rows[2][1]) == pytest.approx(ref.ape["rmse"], abs=1e-6)
    assert float(rows[2][2]) == pytest.approx(ref.ape["std"], abs=1e-6)
    assert cells["ORB-SLAM mono"]["alignment"]["type"] == "sim3"
    md = (out / "table.md").read_text()
    assert "| RGBD-SLAM | " in md and "lvio on fr1_xyz: no result" in md


def test_compare_several_scenes_as_columns(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a_gt, a_est = _pair(tmp_path / "a")
    b_gt, b_est = _pair(tmp_path / "b")
    out = tmp_path / "cmp"
    rc = main(["compare", "--scene", "corridor", str(a_gt), str(a_est), str(a_gt), "--scene", "roadway", str(b_gt),
               str(b_est), "-", "--names", "sysA", "perfect", "--no-plots", "--out", str(out)])
    assert rc == 0
    rows = list(csv.reader((out / "table.csv").open()))
    assert rows[0] == ["system", "corridor RMSE [m]", "corridor STD [m]", "roadway RMSE [m]", "roadway STD [m]"]
    assert float(rows[2][1]) == 0.0 and rows[2][3] == "n/a"  # ground truth against itself; no result on roadway
    assert main(["compare", "--scene", "x", str(a_gt), str(a_est), "--scene", "y", str(b_gt), str(b_est), str(b_est),
                 "--out", str(out)]) == 1
    assert "different numbers of estimates" in capsys.readouterr().err


def test_eval_converts_orbslam_camera_poses_with_calib(tmp_path, capsys):
    from lvio.calibration import Calibration, make_T

    fg, _ = _pair(tmp_path)
    gt = read_tum(fg)
    T_imu_cam = make_T(Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix(), [0.3, -0.1, 0.2])
    cam = Trajectory.from_matrices(gt.t, gt.matrices() @ T_imu_cam)  # what a camera-frame SLAM writes
    fc = tmp_path / "CameraTrajectory.txt"
    write_tum(cam, fc)
    calib = tmp_path / "calib.yaml"
    Calibration(T_imu_cam=T_imu_cam).to_yaml(calib)
    assert main(["eval", str(fg), str(fc), "--format", "orbslam", "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert main(["eval", str(fg), str(fc), "--format", "orbslam", "--calib", str(calib), "--json"]) == 0
    conv = json.loads(capsys.readouterr().out)
    assert raw["frame"].startswith("camera") and conv["frame"].startswith("imu")
    assert raw["ape"]["rmse"] > 0.05 and conv["ape"]["rmse"] < 1e-5  # the lever arm vs. nothing
