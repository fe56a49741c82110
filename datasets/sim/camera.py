"""Low-light camera: ray-cast shading with headlights and mine lamps, auto exposure, sensor noise.

Per frame (global shutter, one pose): one ray per pixel through the radtan-distorted pinhole
(``cv2.undistortPoints`` gives each pixel's normalised ray), cast against the mesh.
Radiance (Lambertian, no shadows, no inter-reflection):

    L = albedo / pi * (E_head + E_lamps + E_ambient) + emission
    E_spot = I * spot(cos theta) * max(0, n . l) / d^2   (headlight cone, smoothstep edge; inverse square)
    E_lamp = P * max(0, n . l) / d^2

Dust: Beer-Lambert transmittance tau = exp(-beta * path inside the cloud) and air-light from the
headlights, L' = tau L + (1 - tau) L_air (image haze).
Sensor: auto exposure meters the mean of the expected image (converged AE) and chooses
exposure in [exposure_min, exposure_max] then analog gain up to gain_max; electrons
S = L * vignetting * sensitivity * exposure (clipped at the full well), shot noise (Gaussian
approximation of Poisson, var = S) + read noise, times gain, sRGB transfer curve, 8-bit,
optional JPEG round trip. Shading runs at ``render_scale`` of the image size (default: full up to
640x360, half above) and is upsampled before the sensor stage; noise is per full-resolution pixel
(``cv2.randn``, seeded per frame via ``cv2.setRNGSeed``: this resets OpenCV's global RNG).
Lens glare: over-bright pixels (lamps) spread a two-scale Gaussian halo. Not modelled: shadows,
inter-reflections, rolling shutter, motion blur.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from lvio.datasets.sim import materials as mt
from lvio.datasets.sim.presets import CameraConfig
from lvio.datasets.sim.roadway import Scene, smoothstep
from lvio.datasets.sim.trajectory import BodyTrajectory

from lvio.calibration import Calibration
from lvio.records import Image

HEADLIGHTS_BODY = np.array([[0.35, 0.28, 0.05], [0.35, -0.28, 0.05]])  # m, in the IMU frame
HEAD_RGB = np.array([1.0, 1.0, 1.0])
LAMP_RGB = np.array([1.0, 0.86, 0.62])  # warm mine lamps


@dataclass
class FrameInfo:
    """What the camera saw/decided for one frame (health as data)."""

    index: int
    t: float
    exposure: float  # s
    gain: float
    mean_level: float  # mean 8-bit value of the output
    saturated: float  # fraction of pixels at 255
    headlights: bool
    lamps_visible: int
    segment_kinds: list[str] = field(default_factory=list)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB [0, 1] (IEC 61966-2-1)."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot of (3, N) component arrays (either may be (3, 1))."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


_LUT_N = 8192
_LUT = np.round(255 * srgb_encode(np.linspace(0, 1, _LUT_N))).astype(np.uint8)


class CameraSim:
    def __init__(self, scene: Scene, traj: BodyTrajectory, calib: Calibration, cfg: CameraConfig, seed: int):
        self.scene, self.traj, self.cfg, self.seed = scene, traj, cfg, seed
        self.T_imu_cam = calib.T_imu_cam
        cam = calib.camera
        scale = cfg.render_scale or (1.0 if cam.width * cam.height <= 640 * 360 else 0.5)
        self.render_shape = (max(1, round(cam.height * scale)), max(1, round(cam.width * scale)))
        hi, wi = self.render_shape
        # Ray through the centre of each render pixel, expressed in full-resolution pixel coordinates.
        u, v = np.meshgrid((np.arange(wi) + 0.5) * cam.width / wi - 0.5, (np.arange(hi) + 0.5) * cam.height / hi - 0.5)
        xy = cam.undistort_points(np.stack([u.ravel(), v.ravel()], -1))
        d = np.column_stack([xy, np.ones(len(xy))])
        self.dirs_cam = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._dirsT = np.ascontiguousarray(self.dirs_cam.T, dtype=np.float32)
        uf, vf = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
        r2 = ((uf.ravel() - cam.cx) ** 2 + (vf.ravel() - cam.cy) ** 2) / (cam.cx**2 + cam.cy**2)
        self.vignette = (1.0 - cfg.vignetting * r2).astype(np.float32)
        self._pix = self.vignette * np.float32(cfg.sensitivity)  # e- per (radiance * s) per pixel
        r2r = ((u.ravel() - cam.cx) ** 2 + (v.ravel() - cam.cy) ** 2) / (cam.cx**2 + cam.cy**2)
        self._vig_r = (1.0 - cfg.vignetting * r2r).astype(np.float32)
        self.shape = (cam.height, cam.width)
        self._emission = mt.emission(scene.material)
        self._dark = np.array([p.dark for p in scene.config.pieces])
        self.info: dict[int, FrameInfo] = {}

    @property
    def period(self) -> float:
        return 1.0 / self.cfg.rate_hz

    def stamps(self) -> np.ndarray:
        n = int(np.floor(self.traj.duration * self.cfg.rate_hz + 1e-9)) + 1
        return np.arange(n) * self.period - self.cfg.time_offset

    def headlights_on(self, t: float) -> bool:
        s = float(self.traj.speed.s(np.array([t]))[0])
        return not bool(self._dark[self.scene.piece_at(np.array([s]))[0]])

    def radiance(self, t: float) -> tuple[np.ndarray, int, bool]:
        """(linear RGB radiance (H*W, 3), lamps in view, headlights on) at true time t."""
        T_wi = self.traj.matrices(np.array([t]))[0]
        T_wc = T_wi @ self.T_imu_cam
        dT = T_wc[:3, :3].astype(np.float32) @ self._dirsT  # (3, N) world ray directions (BLAS gemm)
        o = T_wc[:3, 3]
        t_hit, prim, nrm = self.scene.cast(o, dT.T)
        hit = prim >= 0
        pc = np.where(hit, prim, 0)
        f32 = np.float32
        # Structure of arrays (3, N): each component contiguous, so dot products are 5 cheap passes.
        th = np.where(hit, t_hit, f32(0.0))
        X = T_wc[:3, 3].astype(f32)[:, None] + dT * th
        nT = np.ascontiguousarray(nrm.T)
        nT *= -np.sign(_dot3(nT, dT) + f32(1e-12))
        E = np.zeros(len(th), f32)  # headlight irradiance (white)
        head = self.headlights_on(t)
        if head:
            cone = f32(np.cos(np.radians(self.cfg.headlight_cone_deg)))
            inner = f32(np.cos(np.radians(0.6 * self.cfg.headlight_cone_deg)))
            axis = (T_wi[:3, :3] @ np.array([np.cos(0.05), 0.0, -np.sin(0.05)])).astype(f32)[:, None]
            for pb in HEADLIGHTS_BODY.mean(0, keepdims=True):  # the pair as one source at its midpoint
                pl = (T_wi[:3, :3] @ pb + T_wi[:3, 3]).astype(f32)[:, None]
                lv = X - pl
                inv2 = 1.0 / np.maximum(_dot3(lv, lv), f32(1e-4))
                inv = np.sqrt(inv2)
                spot = smoothstep((_dot3(lv, axis) * inv - cone) * (1 / (inner - cone)))
                lam = np.maximum(f32(0.0), -_dot3(nT, lv) * inv)
                E += f32(self.cfg.headlight_power * len(HEADLIGHTS_BODY)) * spot * lam * inv2
        El = np.zeros(len(th), f32)  # lamp irradiance (warm)
        p_cam = T_wc[:3, 3]
        for lamp in self.scene.lamps:
            if np.linalg.norm(lamp.position - p_cam) > 45.0:
                continue
            lv = X - lamp.position.astype(f32)[:, None]
            inv2 = 1.0 / np.maximum(_dot3(lv, lv), f32(1e-3))
            lam = np.maximum(f32(0.0), -_dot3(nT, lv) * np.sqrt(inv2))
            El += f32(lamp.power) * lam * inv2
        E = E[:, None] * HEAD_RGB.astype(f32) + El[:, None] * LAMP_RGB.astype(f32) + f32(self.cfg.ambient)
        L = self.scene.albedo[pc] * E * f32(1 / np.pi) + self._emission[pc][:, None] * LAMP_RGB.astype(f32)
        L[~hit] = 0.0
        X = X.T
        emissive = hit & (self._emission[pc] > 0)
        lamps_visible = 0
        if emissive.any() and self.scene.lamps:
            lp = np.array([lamp.position for lamp in self.scene.lamps])
            near = np.argmin(((X[emissive][:, None, :] - lp[None]) ** 2).sum(-1), axis=1)
            lamps_visible = len(np.unique(near))
        for cloud in self.scene.dust:
            if np.linalg.norm(cloud.centre - p_cam) > cloud.radii.max() + 30.0:
                continue
            oc = ((o - cloud.centre) @ cloud.axes) / cloud.radii  # (3,) camera centre in the unit sphere
            dc = (dT.T @ cloud.axes.astype(np.float32)) / cloud.radii.astype(np.float32)
            a, b = (dc * dc).sum(1), 2 * (dc @ oc.astype(np.float32))
            c = float(oc @ oc) - 1.0
            disc = b * b - 4 * a * c
            sq = np.sqrt(np.maximum(disc, 0.0))
            far = np.where(hit, t_hit, 30.0)
            t0 = np.clip((-b - sq) / (2 * a), 0.0, far)
            t1 = np.clip((-b + sq) / (2 * a), 0.0, far)
            path = np.where(disc > 0, t1 - t0, 0.0)
            tau = np.exp(-cloud.extinction * path)[:, None]
            air = 0.03 * self.cfg.headlight_power * (1.0 if head else 0.0) + 0.5 * self.cfg.ambient
            L = tau * L + (1 - tau) * air * HEAD_RGB
        return L, lamps_visible, head

    def _glare(self, L: np.ndarray) -> np.ndarray:
        """Lens glare/bloom: very bright pixels (lamps) spread a wide halo (veiling glare)."""
        h, w = self.render_shape
        bright = np.maximum(L - np.float32(2.0), 0.0)
        if not bright.any():
            return L
        img = bright.reshape(h, w, 3)
        small = cv2.resize(img, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
        sig = max(w, h) / 4 * 0.04
        halo = cv2.GaussianBlur(small, (0, 0), sig) * 0.6 + cv2.GaussianBlur(small, (0, 0), 4 * sig) * 0.4
        halo = cv2.resize(halo, (w, h), interpolation=cv2.INTER_LINEAR).reshape(-1, 3)
        return L + np.float32(self.cfg.glare) * halo

    def frame(self, k: int) -> Image:
        """Frame k (exposed at true time k / rate)."""
        return self.render(k * self.period, k)

    def render(self, t: float, k: int = 0) -> Image:
        """The image at true time t (``k`` keys the noise and the :attr:`info` entry)."""
        cfg = self.cfg
        rng = np.random.default_rng([self.seed, 9, k])
        L, lamps_visible, head = self.radiance(t)
        L = self._glare(L)
        f32 = np.float32
        # Converged auto exposure, metered on the expected image at the render resolution.
        meter = float(np.minimum(L * self._vig_r[:, None] * f32(cfg.sensitivity / cfg.full_well),
                                 f32(1.0 / cfg.exposure_min)).mean())
        want = cfg.ae_target / max(meter, 1e-12)
        exposure = float(np.clip(want, cfg.exposure_min, cfg.exposure_max))
        gain = float(np.clip(want / exposure, 1.0, cfg.gain_max))
        L = np.ascontiguousarray(L[:, ::-1]) if cfg.color else (L @ np.array([0.2126, 0.7152, 0.0722], f32))[:, None]
        h, w = self.shape
        ch = L.shape[1]
        if self.render_shape != self.shape:  # shade at the render resolution, sense at the full one
            L = cv2.resize(L.reshape(*self.render_shape, ch), (w, h), interpolation=cv2.INTER_LINEAR).reshape(-1, ch)
        S = L * (self._pix * f32(exposure))[:, None]  # electrons
        np.minimum(S, f32(cfg.full_well), out=S)
        noise = np.empty_like(S)
        cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))  # cv2.randn: 4x faster than numpy here
        cv2.randn(noise, 0.0, 1.0)
        noise *= np.sqrt(S + f32(cfg.read_noise**2))
        S += noise
        S *= f32(gain / cfg.full_well * (_LUT_N - 1))
        np.clip(S, 0, _LUT_N - 1, out=S)
        img = np.take(_LUT, S.astype(np.uint16))
        arr, enc = (img.reshape(h, w, 3), "bgr8") if cfg.color else (img.reshape(h, w), "mono8")
        if cfg.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
            arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        stamp = t - cfg.time_offset
        if cfg.stamp_jitter > 0:
            stamp += float(rng.normal(0.0, cfg.stamp_jitter))
        s = float(self.traj.speed.s(np.array([t]))[0])
        kinds = [g.kind for g in self.scene.segments if g.s0 <= s < g.s1]
        mean = float(np.mean(cv2.mean(arr)[: 3 if arr.ndim == 3 else 1]))
        self.info[k] = FrameInfo(k, t, exposure, gain, mean, np.count_nonzero(arr == 255) / arr.size, head,
                                 lamps_visible, kinds)
        return Image(float(stamp), arr, enc, "camera", "camera")
