"""Low-light camera: ray-cast shading with headlights and mine lamps, auto exposure, sensor noise.

Per frame (global shutter, one pose) the G-buffer (hit distance, triangle id, normal) is built at
the render resolution by adaptive ray casting (:func:`refine_plan`): one ray per pixel of every
second row and column (through the radtan-distorted pinhole: ``cv2.undistortPoints`` gives each
pixel's normalised ray); a pixel between two such samples that hit the *same* triangle lies on
that triangle (the image of a triangle is convex), so its hit is the exact ray/plane intersection
t = t_s (n . d_s) / (n . d); every other pixel (triangle edges, depth edges, misses) gets its own
ray. Only occluders thinner than the sample spacing (2 render pixels) can be missed there.
Radiance (Lambertian, no shadows, no inter-reflection):

    L = albedo / pi * (E_head + E_lamps + E_ambient) + emission
    E_spot = I * spot(cos theta) * max(0, n . l) / d^2   (headlight cone, smoothstep edge; inverse square)
    E_lamp = P * max(0, n . l) / d^2

evaluated for all lights at once in camera-centred coordinates (X = t d):
n . (P - X) = n . P - t (n . d) and |X - P|^2 = t^2 - 2 t (d . P) + |P|^2, the dot products by
one matrix product per frame.
Dust: Beer-Lambert transmittance tau = exp(-beta * path inside the cloud) and air-light from the
headlights, L' = tau L + (1 - tau) L_air (image haze).
Sensor: auto exposure meters the mean of the expected image (converged AE) and chooses
exposure in [exposure_min, exposure_max] then analog gain up to gain_max; electrons
S = L * vignetting * sensitivity * exposure (clipped at the full well), shot noise (Gaussian
approximation of Poisson, var = S) + read noise, times gain, sRGB transfer curve, 8-bit,
optional JPEG round trip. Shading runs at ``render_scale`` of the image size (default: full up to
640x360, half above) and the electron image is upsampled (bilinear) before the noise; noise is per
full-resolution pixel (``cv2.randn``, seeded per frame via ``cv2.setRNGSeed``: this resets
OpenCV's global RNG). Lens glare: over-bright pixels (lamps) spread a two-scale Gaussian halo.
Not modelled: shadows, inter-reflections, rolling shutter, motion blur.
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
LAMP_RANGE = 45.0  # m, mine lamps farther from the camera than this are not shaded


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
    rays: int = 0  # rays cast for the G-buffer (adaptive: fewer than render pixels)


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB [0, 1] (IEC 61966-2-1)."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def _mul(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Small matrix (K, 3) times (3, N) float32 (einsum: BLAS gemm is slow for this shape)."""
    return np.einsum("kj,jn->kn", M.astype(np.float32), X)


_LUT_N = 8192
_LUT = np.round(255 * srgb_encode(np.linspace(0, 1, _LUT_N))).astype(np.uint8)
# The sensor stage works in LUT index units plus an offset that keeps noisy dark pixels positive
# (1024 > 40 sigma of the read noise at the default highest gain), so one 16-bit table lookup does
# the clip at 0 and at white, the sRGB curve and the 8-bit quantisation.
_LUT_OFF = 1024
_LUT16 = _LUT[np.clip(np.arange(2**16) - _LUT_OFF, 0, _LUT_N - 1)]


@dataclass
class RefinePlan:
    """The order in which render pixels are ray cast or filled (adaptive G-buffer, step 2).

    Plan position i holds render pixel ``order[i]`` (flat index into the (h, w) grid): first the
    ``n_coarse`` samples (even row and column, always cast), then ``n_fill`` pixels lying midway
    between the samples ``pairs[0]``/``pairs[1]`` (odd/odd pixels: also the other diagonal
    ``pairs[2]``/``pairs[3]``; plan positions), then the grid border (always cast).
    ``inverse`` maps a render pixel to its plan position.
    """

    order: np.ndarray
    inverse: np.ndarray
    n_coarse: int
    n_fill: int
    pairs: np.ndarray  # (4, n_fill)


def refine_plan(h: int, w: int) -> RefinePlan:
    r, c = np.mgrid[0:h, 0:w]
    r, c = r.ravel(), c.ravel()
    er, ec = r % 2 == 0, c % 2 == 0
    coarse = er & ec
    fill = ~coarse & ((r + 1 < h) | er) & ((c + 1 < w) | ec)
    order = np.concatenate([np.flatnonzero(coarse), np.flatnonzero(fill), np.flatnonzero(~coarse & ~fill)])
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    rf, cf = r[fill], c[fill]
    dr, dc = rf % 2, cf % 2  # offsets to the pair (0 or 1)
    a1, b1 = (rf - dr) * w + (cf - dc), (rf + dr) * w + (cf + dc)
    a2, b2 = (rf - dr) * w + (cf + dc), (rf + dr) * w + (cf - dc)  # the other diagonal (same pair if not odd/odd)
    return RefinePlan(order, inverse, int(coarse.sum()), int(fill.sum()), inverse[np.stack([a1, b1, a2, b2])])


def _rowdot(n: np.ndarray, d: np.ndarray) -> np.ndarray:
    """n_i . d_i for normals (M, 3) and directions (3, M)."""
    return n[:, 0] * d[0] + n[:, 1] * d[1] + n[:, 2] * d[2]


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
        self._plan = refine_plan(hi, wi)
        self._dirsP = np.ascontiguousarray(self.dirs_cam[self._plan.order].T, dtype=np.float32)  # (3, N) plan order
        r2r = ((u.ravel() - cam.cx) ** 2 + (v.ravel() - cam.cy) ** 2) / (cam.cx**2 + cam.cy**2)
        self._vig_r = (1.0 - cfg.vignetting * r2r).astype(np.float32)  # vignetting at the render pixels
        self.shape = (cam.height, cam.width)
        # Per-triangle tables with one extra all-zero row: a miss (id -1) reads it.
        order = [2, 1, 0] if cfg.color else [0, 1, 2]  # shade straight into the output channel order
        self._alb = np.vstack([scene.albedo[:, order] / np.pi, np.zeros((1, 3))]).astype(np.float32)
        self._em = np.append(mt.emission(scene.material), 0.0).astype(np.float32)
        self._emissive = self._em > 0
        self._lamp_rgb = LAMP_RGB[order].astype(np.float32)
        self._luma = np.array([0.2126, 0.7152, 0.0722], np.float32)
        self._dark = np.array([p.dark for p in scene.config.pieces])
        self._lamp_pos = np.array([lp.position for lp in scene.lamps]).reshape(-1, 3)
        self._lamp_pow = np.array([lp.power for lp in scene.lamps], np.float32)
        n = cam.width * cam.height * (3 if cfg.color else 1)
        self._buf = [np.empty(n, np.float32) for _ in range(3)]  # sensor-stage work buffers (reused)
        self._idx = np.empty(n, np.uint16)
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

    def _cast(self, o: np.ndarray, D: np.ndarray):
        """Cast rays (3, M) from ``o``: (t_hit (0: miss), triangle id int32 (-1: miss), normals (M, 3))."""
        from lvio._open3d import o3d

        rays = np.empty((D.shape[1], 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = D.T
        ans = self.scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=0)
        prim = ans["primitive_ids"].numpy().view(np.int32)
        return np.where(prim >= 0, ans["t_hit"].numpy(), np.float32(0.0)), prim, ans["primitive_normals"].numpy()

    def gbuffer(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """G-buffer in plan order: (t (N,) 0 on a miss, triangle id (N,) -1 on a miss, normals (N, 3),
        world ray directions (3, N), rays cast)."""
        p = self._plan
        nc, nf = p.n_coarse, p.n_fill
        D = _mul(T_wc[:3, :3], self._dirsP)  # (3, N) world ray directions
        o = T_wc[:3, 3].astype(np.float32)
        n_pix = D.shape[1]
        t = np.empty(n_pix, np.float32)
        prim = np.empty(n_pix, np.int32)
        nrm = np.empty((n_pix, 3), np.float32)
        t[:nc], prim[:nc], nrm[:nc] = self._cast(o, D[:, :nc])
        a1, b1, a2, b2 = p.pairs
        pc = prim[:nc]
        same1 = pc[a1] == pc[b1]
        src = np.where(same1, a1, a2)
        ok = same1 | (pc[a2] == pc[b2])
        ps = pc[src]
        ns = np.take(nrm, src, axis=0)
        den = _rowdot(ns, D[:, nc:nc + nf])
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = t[src] * _rowdot(nrm[:nc], D[:, :nc])[src] / den  # ray/plane: t_s (n . d_s) / (n . d)
        ok &= (ps < 0) | ((np.abs(den) > 1e-6) & (tf > 0) & np.isfinite(tf))
        t[nc:nc + nf] = np.where(ps >= 0, tf, np.float32(0.0))
        prim[nc:nc + nf], nrm[nc:nc + nf] = ps, ns
        recast = np.concatenate([nc + np.flatnonzero(~ok), np.arange(nc + nf, n_pix)])
        t[recast], prim[recast], nrm[recast] = self._cast(o, D[:, recast])
        return t, prim, nrm, D, nc + len(recast)

    def radiance(self, t: float) -> tuple[np.ndarray, int, bool, int]:
        """(linear radiance (N, 3) in output channel order, lamps in view, headlights on, rays cast) at time t."""
        f32 = np.float32
        T_wi = self.traj.matrices(np.array([t]))[0]
        T_wc = T_wi @ self.T_imu_cam
        o = T_wc[:3, 3]
        th, prim, nrm, dT, rays = self.gbuffer(T_wc)
        nT = np.ascontiguousarray(nrm.T)
        hit = prim >= 0
        head = self.headlights_on(t)
        # Lights relative to the camera centre: rows of Q (headlight pair as one source at its midpoint).
        pos, power, eps = [], [], []
        if head:
            pos.append(T_wi[:3, :3] @ HEADLIGHTS_BODY.mean(0) + T_wi[:3, 3] - o)
            power.append(self.cfg.headlight_power * len(HEADLIGHTS_BODY))
            eps.append(1e-4)
        near = np.linalg.norm(self._lamp_pos - o, axis=1) <= LAMP_RANGE if len(self._lamp_pos) else np.zeros(0, bool)
        pos += list(self._lamp_pos[near] - o)
        power += list(self._lamp_pow[near])
        eps += [1e-3] * int(near.sum())
        nd = (nT * dT).sum(0)  # n . d
        E = np.zeros((2, len(th)), f32)  # headlight (white), lamps (warm)
        if pos:
            Q = np.array(pos, f32)
            axis = (T_wi[:3, :3] @ np.array([np.cos(0.05), 0.0, -np.sin(0.05)])).astype(f32)
            dP = _mul(np.vstack([Q, axis[None]]), dT)  # (K + 1, N): d . P_k and d . axis
            nP = _mul(Q, nT)  # (K, N)
            flip = np.where(nd + f32(1e-12) > 0, f32(-1.0), f32(1.0))  # normals towards the camera
            inv = dP[:-1] * (f32(-2.0) * th)  # |X - P|^2 = t^2 - 2 t (d . P) + |P|^2, then 1 / |X - P|
            inv += th * th
            inv += (Q * Q).sum(1)[:, None]
            np.maximum(inv, np.array(eps, f32)[:, None], out=inv)
            np.sqrt(inv, out=inv)
            np.divide(f32(1.0), inv, out=inv)
            Ek = nP  # n . (P - X) with n towards the camera, then the irradiance
            Ek *= flip
            Ek += th * np.abs(nd)
            np.maximum(Ek, f32(0.0), out=Ek)
            Ek *= inv
            Ek *= inv
            Ek *= inv
            Ek *= np.array(power, f32)[:, None]
            if head:
                cone = f32(np.cos(np.radians(self.cfg.headlight_cone_deg)))
                inner = f32(np.cos(np.radians(0.6 * self.cfg.headlight_cone_deg)))
                cosa = (th * dP[-1] - f32(Q[0] @ axis)) * inv[0]
                cosa -= cone
                cosa *= 1 / (inner - cone)
                E[0] = Ek[0] * smoothstep(cosa)
                Ek = Ek[1:]
            if len(Ek):
                E[1] = Ek.sum(0)
        E[0] += f32(self.cfg.ambient)
        lamps_visible = 0
        emissive = np.take(self._emissive, prim)
        if emissive.any() and len(self._lamp_pos):
            X = (o[:, None] + dT[:, emissive] * th[emissive]).T
            lamps_visible = len(np.unique(np.argmin(((X[:, None, :] - self._lamp_pos[None]) ** 2).sum(-1), axis=1)))
        taus = []
        for cloud in self.scene.dust:
            if np.linalg.norm(cloud.centre - o) > cloud.radii.max() + 30.0:
                continue
            M = (cloud.axes / cloud.radii).T.astype(f32)  # world -> unit-sphere coordinates
            oc = (M @ (o - cloud.centre)).astype(f32)
            dc = _mul(M, dT)
            a, b = (dc * dc).sum(0), f32(2.0) * _mul(oc[None], dc)[0]
            disc = b * b - f32(4.0) * a * f32(oc @ oc - 1.0)
            sq = np.sqrt(np.maximum(disc, f32(0.0)))
            far = np.where(hit, th, f32(30.0))
            path = np.where(disc > 0, np.clip((-b + sq) / (2 * a), 0.0, far) - np.clip((-b - sq) / (2 * a), 0.0, far),
                            f32(0.0))
            taus.append(np.exp(-f32(cloud.extinction) * path))
        # From here on in image (raster) order: the per-pixel albedo and the radiance.
        inv = self._plan.inverse
        prim = np.take(prim, inv)
        L = np.take(self._alb, prim, axis=0)  # a miss (-1) reads the zero row
        E3 = np.take(E[1], inv)[:, None] * self._lamp_rgb
        E3 += np.take(E[0], inv)[:, None]
        L *= E3
        emissive = np.take(self._emissive, prim)
        if emissive.any():
            L[emissive] += self._em[prim[emissive]][:, None] * self._lamp_rgb
        air = f32(0.03 * self.cfg.headlight_power * (1.0 if head else 0.0) + 0.5 * self.cfg.ambient)
        for tau in taus:
            tau = np.take(tau, inv)[:, None]
            L = tau * L + (1 - tau) * air  # headlight air-light is white
        return L, lamps_visible, head, rays

    def _glare(self, L: np.ndarray) -> np.ndarray:
        """Lens glare/bloom: very bright pixels (lamps) spread a wide halo (veiling glare)."""
        h, w = self.render_shape
        if L.max() <= 2.0:
            return L
        img = np.maximum(L - np.float32(2.0), 0.0).reshape(h, w, 3)
        small = cv2.resize(img, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
        sh, sw = small.shape[:2]
        sig = max(w, h) / 4 * 0.04
        # The wide (4 sigma) lobe is blurred on a 4x smaller image: same halo, 1/16 of the work.
        tiny = cv2.resize(small, (max(sw // 4, 1), max(sh // 4, 1)), interpolation=cv2.INTER_AREA)
        wide = cv2.resize(cv2.GaussianBlur(tiny, (0, 0), sig * sw / max(sw // 4, 1) / 4), (sw, sh),
                          interpolation=cv2.INTER_LINEAR)
        halo = cv2.GaussianBlur(small, (0, 0), sig) * 0.6 + wide * 0.4
        halo = cv2.resize(halo, (w, h), interpolation=cv2.INTER_LINEAR).reshape(-1, 3)
        halo *= np.float32(self.cfg.glare)
        L += halo
        return L

    def frame(self, k: int) -> Image:
        """Frame k (exposed at true time k / rate)."""
        return self.render(k * self.period, k)

    def render(self, t: float, k: int = 0) -> Image:
        """The image at true time t (``k`` keys the noise and the :attr:`info` entry)."""
        cfg = self.cfg
        f32 = np.float32
        rng = np.random.default_rng([self.seed, 9, k])
        L, lamps_visible, head, rays = self.radiance(t)
        L = self._glare(L)
        # Converged auto exposure, metered on the expected image at the render resolution:
        # mean(min(U sensitivity / full_well, 1 / exposure_min)) with U = L * vignetting.
        U = L * self._vig_r[:, None]
        c = cfg.sensitivity / cfg.full_well
        meter = float(np.minimum(U, f32(1.0 / (cfg.exposure_min * c))).mean()) * c
        want = cfg.ae_target / max(meter, 1e-12)
        exposure = float(np.clip(want, cfg.exposure_min, cfg.exposure_max))
        gain = float(np.clip(want / exposure, 1.0, cfg.gain_max))
        if not cfg.color:
            U = np.einsum("nc,c->n", U, self._luma)[:, None]
        h, w = self.shape
        ch = U.shape[1]
        # Electrons S at the render pixels (vignetting is smooth), upsampled to the sensor's pixels, in
        # output units: q = kS + offset with k = gain / full_well * (LUT_N - 1) (the 8-bit LUT's index).
        kq = gain / cfg.full_well * (_LUT_N - 1)
        U *= f32(cfg.sensitivity * exposure * kq)
        U += f32(_LUT_OFF)
        Sr = U.reshape(*self.render_shape, ch)
        S, V, noise = self._buf
        if self.render_shape != self.shape:
            out = cv2.resize(Sr, (w, h), dst=S.reshape(h, w, ch) if ch > 1 else S.reshape(h, w),
                             interpolation=cv2.INTER_LINEAR)
            if not np.shares_memory(out, S):  # cv2 reallocated (it should not): copy
                S[:] = out.ravel()
        else:
            S[:] = Sr.ravel()
        np.minimum(S, f32(cfg.full_well * kq + _LUT_OFF), out=S)  # full well
        # Shot + read noise: sigma_q = k sqrt(S + r^2) = sqrt(k) sqrt(q - offset + k r^2).
        cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))  # cv2.randn: 4x faster than numpy here
        cv2.randn(noise, 0.0, float(np.sqrt(kq)))
        np.add(S, f32(kq * cfg.read_noise**2 - _LUT_OFF), out=V)
        np.sqrt(V, out=V)
        np.multiply(noise, V, out=noise)
        S += noise
        sig_max = kq * np.sqrt(cfg.full_well + cfg.read_noise**2)  # largest noise sigma, LUT units
        if kq * cfg.read_noise * 40 > _LUT_OFF or cfg.full_well * kq + _LUT_OFF + 40 * sig_max > 2**16 - 1:
            np.clip(S, 0, 2**16 - 1, out=S)  # only for configs outside the table's margins
        np.copyto(self._idx, S, casting="unsafe")
        img = np.take(_LUT16, self._idx)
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
                                 lamps_visible, kinds, rays)
        return Image(float(stamp), arr, enc, "camera", "camera")
