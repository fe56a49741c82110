"""EuRoC ASL loader on the real V1_01 micro sample: counts, spans, calibration, order, seeking."""

from __future__ import annotations

import numpy as np
import pytest
from lvio.datasets.base import Dataset
from lvio.datasets.euroc import EurocDataset

from lvio.errors import DataError
from lvio.records import Image, ImuBatch

T_BS_CAM0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])


@pytest.fixture
def euroc(shared):
    return EurocDataset(shared("euroc_v101_micro"))


def test_counts_spans_and_protocol(euroc):
    assert isinstance(euroc, Dataset)
    assert len(euroc) == 95 and len(euroc.imu_t) == 29120
    assert euroc.sensors == {"imu", "camera"}
    info = euroc.topics()
    assert info["cam0"].count == 95 and info["imu0"].count == 29120
    assert info["cam0"].t_end - info["cam0"].t_start == pytest.approx(4.7, abs=1e-6)
    assert info["imu0"].t_end - info["imu0"].t_start == pytest.approx(145.595, abs=1e-3)
    assert info["imu0"].rate_hz == pytest.approx(200.0, rel=1e-3) and info["cam0"].rate_hz == pytest.approx(20, rel=1e-3)
    assert euroc.time_range[0] == pytest.approx(1403715273.262143, abs=1e-6)
    gt = euroc.ground_truth
    assert gt is not None and gt.t[0] <= euroc.time_range[0] + 1e-3 and gt.t[-1] >= euroc.cam_t[-1]


def test_calibration_from_sensor_yaml(euroc):
    cal = euroc.calibration
    np.testing.assert_allclose(cal.T_imu_cam, T_BS_CAM0, atol=1e-6)  # T_BS = T_imu_cam (body = IMU)
    cam = cal.camera
    assert (cam.width, cam.height) == (752, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion_model == "radtan" and cam.distortion[0] == pytest.approx(-0.28340811)
    assert cal.imu.gyro_noise_density == pytest.approx(1.6968e-4) and cal.imu.accel_random_walk == pytest.approx(3e-3)
    np.testing.assert_allclose(cal.T_imu_lidar, np.eye(4))


def test_iteration_order_and_content(euroc):
    ms = list(euroc)
    stamps = [m.stamp for m in ms]
    assert stamps == sorted(stamps)
    imgs = [m for m in ms if isinstance(m, Image)]
    imu = ImuBatch.concat([m for m in ms if isinstance(m, ImuBatch)])
    assert len(imgs) == 95 and len(imu) == 29120
    np.testing.assert_array_equal(imu.t, euroc.imu_t)
    assert imgs[0].array.shape == (480, 752) and imgs[0].encoding == "mono8" and imgs[0].array.dtype == np.uint8
    # every IMU sample up to a frame's time arrives before that frame
    for m_prev, m in zip(ms, ms[1:], strict=False):
        if isinstance(m, Image) and isinstance(m_prev, ImuBatch):
            assert m_prev.t[-1] <= m.stamp


def test_random_access_and_seek(euroc):
    t = float(euroc.cam_t[40])
    part = list(euroc.read(start=t, end=t + 0.5))
    imgs = [m for m in part if isinstance(m, Image)]
    assert [m.stamp for m in imgs] == pytest.approx(euroc.cam_t[40:50].tolist())
    imu = ImuBatch.concat([m for m in part if isinstance(m, ImuBatch)])
    assert imu.t[0] >= t and imu.t[-1] < t + 0.5 and len(imu) == 100
    assert euroc.image_at(t + 0.02).stamp == pytest.approx(euroc.cam_t[40])
    assert euroc.image_at(t + 0.03).stamp == pytest.approx(euroc.cam_t[41])
    np.testing.assert_array_equal(euroc.image(40).array, imgs[0].array)
    late = list(euroc.read(start=float(euroc.cam_t[-1]) + 1.0, kinds=["imu"]))
    assert all(isinstance(m, ImuBatch) for m in late)
    assert sum(len(m) for m in late) == int(np.sum(euroc.imu_t >= euroc.cam_t[-1] + 1.0))
    with pytest.raises(IndexError):
        euroc.image(95)


def test_not_an_euroc_folder(tmp_path):
    with pytest.raises(DataError, match="no mav0"):
        EurocDataset(tmp_path)
