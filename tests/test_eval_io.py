"""Trajectory readers: formats, unit detection, malformed input, duplicates, frames, bags."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.datasets.trajectory import (
    Trajectory,
    change_body_frame,
    detect_format,
    read_asl_csv,
    read_kitti,
    read_lvio,
    read_orbslam,
    read_trajectory,
    read_tum,
    write_tum,
)
from scipy.spatial.transform import Rotation

from lvio.calibration import make_T
from lvio.errors import DataError


def _traj(n=20, seed=0) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = 1305031102.0 + np.arange(n) * 0.1
    return Trajectory(t, rng.normal(size=(n, 3)), Rotation.random(n, random_state=seed).as_quat(), "x")


def test_tum_roundtrip_with_comments_and_ns(tmp_path):
    tr = _traj()
    f = tmp_path / "a.txt"
    write_tum(tr, f)
    f.write_text("# timestamp tx ty tz qx qy qz qw\n\n" + f.read_text())
    back = read_tum(f)
    assert np.allclose(back.t, tr.t, atol=1e-6) and np.allclose(back.p, tr.p, atol=1e-6)
    assert np.allclose(np.abs(np.sum(back.q * tr.q, axis=1)), 1.0, atol=1e-8)
    # ORB-SLAM3's EuRoC writer: nanoseconds
    ns = tmp_path / "ns.txt"
    data = np.column_stack([np.round(tr.t * 1e9), tr.p, tr.q])
    np.savetxt(ns, data, fmt=["%.0f"] + ["%.9f"] * 7)
    assert np.allclose(read_tum(ns).t, tr.t, atol=1e-6)


def test_asl_csv_is_wxyz_and_ns(tmp_path):
    f = tmp_path / "gt.csv"
    f.write_text("#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x\n"
                 "1403715524907143168,1,2,3,1,0,0,0,9\n1403715524912143104,1,2,3,0,1,0,0,9\n")
    tr = read_asl_csv(f)
    assert tr.t[0] == pytest.approx(1403715524.907143168) and np.allclose(tr.q[1], [1, 0, 0, 0])


def test_kitti_rows_with_times_file_and_index(tmp_path):
    tr = _traj(12)
    rows = tr.matrices()[:, :3, :4].reshape(-1, 12)
    f, ft = tmp_path / "00.txt", tmp_path / "times.txt"
    np.savetxt(f, rows, fmt="%.12e")
    np.savetxt(ft, tr.t - tr.t[0], fmt="%.6e")
    k = read_kitti(f, ft)
    assert np.allclose(k.matrices(), tr.matrices(), atol=1e-9) and np.allclose(k.t, tr.t - tr.t[0])
    assert np.allclose(read_kitti(f).t, np.arange(12))  # the frame index
    assert detect_format(f) == "kitti"
    np.savetxt(ft, np.arange(5))
    with pytest.raises(DataError, match="5 times for 12 poses"):
        read_kitti(f, ft)
    bad = tmp_path / "bad.txt"
    r = rows.copy()
    r[3, 0] = 5.0
    np.savetxt(bad, r)
    with pytest.raises(DataError, match="line 4 is not a rotation"):
        read_kitti(bad)


def test_orbslam_outputs_are_camera_frame(tmp_path):
    tr = _traj()
    tum = tmp_path / "KeyFrameTrajectory.txt"
    write_tum(tr, tum)
    kitti = tmp_path / "CameraTrajectory.txt"
    np.savetxt(kitti, tr.matrices()[:, :3, :4].reshape(-1, 12))
    a, b = read_orbslam(tum), read_orbslam(kitti)
    assert a.frame == b.frame == "camera"
    assert len(a) == len(b) == len(tr) and np.allclose(b.t, np.arange(len(tr)))


def test_change_body_frame_recovers_imu_poses():
    imu = _traj()
    T_imu_cam = make_T(Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix(), [0.05, -0.02, 0.01])
    cam = Trajectory.from_matrices(imu.t, imu.matrices() @ T_imu_cam, frame="camera")  # T_w_cam = T_w_imu T_imu_cam
    back = change_body_frame(cam, T_imu_cam, "imu")
    assert back.frame == "imu" and np.allclose(back.matrices(), imu.matrices(), atol=1e-12)


def test_lvio_run_folder_and_autodetect(tmp_path):
    tr = _traj()
    write_tum(tr, tmp_path / "trajectory.tum")
    assert detect_format(tmp_path) == "lvio"
    got = read_trajectory(tmp_path)
    assert got.frame == "imu" and len(got) == len(tr)
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(DataError, match="no trajectory.tum"):
        read_lvio(tmp_path / "empty_run")
    with pytest.raises(DataError, match="unknown trajectory format"):
        read_trajectory(tmp_path / "trajectory.tum", "g2o")


@pytest.mark.parametrize("content,match", [
    ("1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n", "non-numeric value on line 2: '2.0 0 0 x 0 0 0 1'"),
    ("1.0 0 0 0 0 0 0 1\n\n2.0 0 0 0 0 0 1\n", "line 3 has 7 columns, expected 8"),
    ("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n", "non-finite value .* on line 2"),
    ("1.0 0 0 0 0 0 0 0\n", "zero quaternion on line 1"),
    ("# only a comment\n", "holds no poses"),
])
def test_malformed_tum_lines_name_line_and_content(tmp_path, content, match):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(DataError, match=match):
        read_tum(f)


def test_duplicate_timestamps(tmp_path):
    f = tmp_path / "dup.txt"
    f.write_text("# hdr\n1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n2.0 3 0 0 0 0 0 1\n3.0 4 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"duplicate timestamp 2.000000000 s on lines 3 and 4 \(2 duplicates\)"):
        read_tum(f)
    assert read_tum(f, duplicates="first").p[:, 0].tolist() == [0, 1, 4]
    assert read_tum(f, duplicates="last").p[:, 0].tolist() == [0, 3, 4]
    assert len(read_tum(f, duplicates="keep")) == 5


def test_unsorted_file_is_sorted(tmp_path):
    f = tmp_path / "u.txt"
    f.write_text("3.0 3 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    tr = read_tum(f)
    assert tr.t.tolist() == [1, 2, 3] and tr.p[:, 0].tolist() == [1, 2, 3]


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_trajectory(tmp_path / "nope.txt")


# ------------------------------------------------------------------------------------ bags


def _write_ros2_bag(path, tr: Trajectory):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    P, Q, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    PS, Odom, PathM = T["geometry_msgs/msg/PoseStamped"], T["nav_msgs/msg/Odometry"], T["nav_msgs/msg/Path"]
    PWC, TwC, Tw, V3 = (T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"],
                        T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/Vector3"])
    TS, Tf, TFM = T["geometry_msgs/msg/TransformStamped"], T["geometry_msgs/msg/Transform"], T["tf2_msgs/msg/TFMessage"]

    def hdr(t, frame="map"):
        return Header(stamp=Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9))), frame_id=frame)

    def pose(i):
        return Pose(position=P(x=tr.p[i, 0], y=tr.p[i, 1], z=tr.p[i, 2]),
                    orientation=Q(x=tr.q[i, 0], y=tr.q[i, 1], z=tr.q[i, 2], w=tr.q[i, 3]))

    def tf(i, parent, child):
        return TS(header=hdr(tr.t[i], parent), child_frame_id=child,
                  transform=Tf(translation=V3(x=tr.p[i, 0], y=tr.p[i, 1], z=tr.p[i, 2]),
                               rotation=Q(x=tr.q[i, 0], y=tr.q[i, 1], z=tr.q[i, 2], w=tr.q[i, 3])))

    with Writer(path, version=9) as w:
        c_ps = w.add_connection("/pose", PS.__msgtype__, typestore=ts)
        c_od = w.add_connection("/odom", Odom.__msgtype__, typestore=ts)
        c_pa = w.add_connection("/path", PathM.__msgtype__, typestore=ts)
        c_tf = w.add_connection("/tf", TFM.__msgtype__, typestore=ts)
        zero_tw = TwC(twist=Tw(linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36))
        for i in range(len(tr)):
            ns = int(tr.t[i] * 1e9)
            w.write(c_ps, ns, ts.serialize_cdr(PS(header=hdr(tr.t[i]), pose=pose(i)), PS.__msgtype__))
            od = Odom(header=hdr(tr.t[i], "odom"), child_frame_id="base_link",
                      pose=PWC(pose=pose(i), covariance=np.zeros(36)), twist=zero_tw)
            w.write(c_od, ns, ts.serialize_cdr(od, Odom.__msgtype__))
            msg = TFM(transforms=[tf(i, "odom", "base_link"), tf(i, "base_link", "camera")])
            w.write(c_tf, ns, ts.serialize_cdr(msg, TFM.__msgtype__))
            if i in (len(tr) // 2, len(tr) - 1):  # an early partial path, then the full one
                path_msg = PathM(header=hdr(tr.t[i]), poses=[PS(header=hdr(tr.t[k]), pose=pose(k)) for k in range(i + 1)])
                w.write(c_pa, ns, ts.serialize_cdr(path_msg, PathM.__msgtype__))


def test_bag_topics_pose_odometry_path_tf(tmp_path):
    from lvio.datasets.trajectory_bag import read_bag_trajectory, trajectory_topics

    tr = _traj(15)
    bag = tmp_path / "traj_bag"
    _write_ros2_bag(bag, tr)
    assert {t for t, _, _ in trajectory_topics(bag)} == {"/pose", "/odom", "/path", "/tf"}
    for topic in ("/pose", "/odom", "/path", "/tf:odom->base_link"):
        got = read_trajectory(bag, topic=topic)
        assert len(got) == len(tr), topic
        assert np.allclose(got.t, tr.t, atol=1e-6) and np.allclose(got.p, tr.p) and np.allclose(got.q, tr.q), topic
    assert read_bag_trajectory(bag, "/odom").frame == "base_link"
    with pytest.raises(DataError, match="4 pose topics"):
        read_bag_trajectory(bag)
    with pytest.raises(DataError, match="needs the frames"):
        read_bag_trajectory(bag, "/tf")
    with pytest.raises(DataError, match="no transform map->base_link"):
        read_bag_trajectory(bag, "/tf:map->base_link")
    with pytest.raises(DataError, match="not found or carries no poses"):
        read_bag_trajectory(bag, "/imu")


def test_ros1_bag_odometry(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    tr = _traj(10)
    bag = tmp_path / "odom.bag"
    V3 = T["geometry_msgs/msg/Vector3"]
    with Writer(bag) as w:
        c = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for i in range(len(tr)):
            sec = int(tr.t[i])
            hdr = T["std_msgs/msg/Header"](seq=i, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((tr.t[i] - sec) * 1e9))),
                                           frame_id="odom")
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=tr.p[i, 0], y=tr.p[i, 1], z=tr.p[i, 2]),
                                               orientation=T["geometry_msgs/msg/Quaternion"](x=tr.q[i, 0], y=tr.q[i, 1], z=tr.q[i, 2], w=tr.q[i, 3]))
            tw = T["geometry_msgs/msg/Twist"](linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0))
            msg = T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base_link",
                                             pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                             twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))
            w.write(c, int(tr.t[i] * 1e9), ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
    assert detect_format(bag) == "bag"
    got = read_trajectory(bag)  # the only pose topic
    assert np.allclose(got.t, tr.t, atol=1e-6) and np.allclose(got.p, tr.p) and got.frame == "base_link"
