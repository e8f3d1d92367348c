"""Tiny synthetic indoor sequences with exact ground truth, rendered by NumPy ray casting.
Notebook: 01_lidar_projection.

A room (textured walls and floor, a **textureless ceiling** -- or, with ``ceiling="textured"``, a ceiling
with tiles, lamps and vents), textured furniture boxes and one
**moving object** (an upright textured cylinder: the "moving person"), lit by a fixed point light with
Lambertian, view-independent shading (so brightness constancy holds everywhere except where the scene
itself moves). A handheld-like camera with smooth 6-DoF motion (yaw sweeps, looking up at the ceiling,
roll wobble, varying speed) films it, and a multi-beam spinning LiDAR, mounted with an offset
``T_cam_lidar``, scans the same scene; its points become sparse depth through
:func:`selfdeco_lite.geometry.lidar_to_sparse_depth`.

World frame: x right, y forward, z up, metres; the floor is ``z = 0``. Cameras: OpenCV frame.
LiDAR frame: x forward, y left, z up (Velodyne convention).

Everything is a deterministic function of the seed and the config.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .geometry import accumulate_sweeps, lidar_to_sparse_depth
from .io import SequenceWriter, atomic_write

__all__ = ["CEILINGS", "LidarConfig", "SynthConfig", "Scene", "SyntheticSequence", "default_T_cam_lidar",
           "make_scene", "make_world", "generate_sequence", "write_synthetic", "write_synthetic_dataset",
           "intrinsics_for"]

_EPS = 1e-6
CEILING_ID = 5  # material id of the ceiling
CEILINGS = ("plain", "textured")
"""Ceiling styles: ``plain`` (uniform albedo: the images say nothing there) or ``textured`` (tiles, lamps,
vents: something for the photometric term to hold on to where the LiDAR is blind)."""
DEFAULT_MAX_DEPTH = 10.0  # metres: every synthetic room fits (diagonal < 10 m); the model's and baselines' cap
_INF = np.inf

# Rotation taking LiDAR axes (x fwd, y left, z up) to camera axes (x right, y down, z fwd).
_R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def default_T_cam_lidar(offset=(0.0, -0.08, -0.03)) -> np.ndarray:
    """LiDAR mounted 8 cm above and 3 cm behind the camera, axes aligned (4, 4), LiDAR -> camera."""
    T = np.eye(4)
    T[:3, :3] = _R_CAM_LIDAR
    T[:3, 3] = offset
    return T


@dataclass
class LidarConfig:
    """A spinning multi-beam LiDAR.

    Attributes:
        beams: number of laser rings.
        elevation_deg: (lowest, highest) ring elevation, degrees, evenly spaced.
        azimuth_step_deg: horizontal angular resolution.
        max_range: returns beyond this (metres) are dropped.
        range_noise: std of Gaussian range noise (metres); 0 gives exact geometry.
        sweeps: number of sweeps accumulated into one sparse map (the paper: 0.3 s of scans).
        rate_hz: sweep rate, used to time accumulated sweeps.
        T_cam_lidar: (4, 4) LiDAR -> camera transform, nested lists (JSON friendly).
        see_ceiling: whether the ceiling returns echoes. ``False`` (default) reproduces the paper's
            situation -- the ceiling is what the LiDAR "is not able to measure" (on its robot the
            sensors face sideways) -- even when the handheld camera pitches up; ``True`` is a purely
            rigid mount that measures whatever its beams hit.
    """

    beams: int = 16
    elevation_deg: tuple[float, float] = (-15.0, 15.0)
    azimuth_step_deg: float = 0.4
    max_range: float = 20.0
    range_noise: float = 0.0
    sweeps: int = 1
    rate_hz: float = 10.0
    T_cam_lidar: list = field(default_factory=lambda: default_T_cam_lidar().tolist())
    see_ceiling: bool = False


@dataclass
class SynthConfig:
    """What to render. Sizes are tiny by default so that notebooks and tests run in seconds."""

    width: int = 160
    height: int = 120
    frames: int = 10
    seed: int = 0
    fps: float = 10.0
    hfov_deg: float = 70.0
    supersample: int = 2
    n_boxes: int = 4
    moving_object: bool = True
    motion_speed: float = 2.0  # time scale of the camera motion (see make_world)
    ceiling: str = "plain"  # CEILINGS: plain (textureless) or textured
    lidar: LidarConfig = field(default_factory=LidarConfig)


def intrinsics_for(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Square-pixel pinhole ``K`` with the principal point at the image centre ``((W-1)/2, (H-1)/2)``."""
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)


# ----------------------------------------------------------------------------- textures


def _periodic_noise(rng: np.random.Generator, size: int, beta: float, min_period: float) -> np.ndarray:
    """Seamless (periodic) band-limited noise with a 1/f^beta spectrum, normalised to [0, 1]."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f > 0, np.maximum(f, 1.0 / size) ** (-beta / 2 - 0.5), 0.0) * (f < 1.0 / min_period)
    spec = amp * np.exp(2j * np.pi * rng.random(f.shape))
    n = np.fft.irfft2(spec, s=(size, size))
    n -= n.min()
    return n / max(n.max(), 1e-12)


def _palette(rng: np.random.Generator, k: int) -> np.ndarray:
    base = rng.uniform(0.15, 0.9, size=3)
    return np.clip(base + rng.normal(0, 0.25, size=(k, 3)), 0.05, 0.95)


def _make_texture(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    """An RGB texture (size, size, 3) float32 in [0, 1]: noise mapped through a palette, plus shapes."""
    import cv2

    cols = _palette(rng, 3)
    n1 = _periodic_noise(rng, size, beta=1.6, min_period=4.0)
    n2 = _periodic_noise(rng, size, beta=0.8, min_period=3.5)
    if kind == "wood":  # anisotropic grain
        n1 = np.roll(np.repeat(n1[:, :: 8], 8, axis=1), 3, axis=1)[:, :size]
        n1 = cv2.GaussianBlur(n1, (0, 0), sigmaX=6, sigmaY=0.8)
        n1 = (n1 - n1.min()) / max(np.ptp(n1), 1e-12)
    w1 = n1[..., None]
    tex = cols[0] * (1 - w1) + cols[1] * w1
    tex = tex * (0.75 + 0.5 * n2[..., None])
    if kind in ("wall", "person"):
        for _ in range(int(rng.integers(6, 14))):  # posters, tiles, frames: corners for keypoints
            c = tuple(float(x) for x in _palette(rng, 1)[0])
            x0, y0 = rng.integers(0, size, 2)
            w, h = rng.integers(size // 16, size // 5, 2)
            if rng.random() < 0.5:
                cv2.rectangle(tex, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), c, -1, cv2.LINE_AA)
            else:
                cv2.circle(tex, (int(x0), int(y0)), int(w // 2), c, -1, cv2.LINE_AA)
    if kind == "floor":  # tiles
        period = size // 8
        grout = ((np.arange(size) % period) < 2)
        tex[grout, :, :] *= 0.6
        tex[:, grout, :] *= 0.6
    if kind == "ceiling":  # pale acoustic tiles, lamps and vents
        tex = 0.78 + 0.12 * (tex - tex.mean()) / max(float(np.ptp(tex)), 1e-12)
        period = size // 4
        grid = (np.arange(size) % period) < 2
        tex[grid, :, :] *= 0.72
        tex[:, grid, :] *= 0.72
        for _ in range(int(rng.integers(3, 6))):
            x0, y0 = rng.integers(0, size - size // 6, 2)
            w, h = rng.integers(size // 12, size // 6, 2)
            bright = rng.random() < 0.6
            c = (0.98, 0.97, 0.9) if bright else tuple(float(x) for x in 0.3 * _palette(rng, 1)[0])
            cv2.rectangle(tex, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), c, -1, cv2.LINE_AA)
    return np.clip(tex, 0, 1).astype(np.float32)


def _sample_texture(tex: np.ndarray, s: np.ndarray, t: np.ndarray, texels_per_m: float) -> np.ndarray:
    """Bilinear lookup with wrap-around; ``s, t`` in metres on the surface. Returns (N, 3)."""
    n = tex.shape[0]
    x = s * texels_per_m - 0.5
    y = t * texels_per_m - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.astype(np.int64) % n
    y0 = y0.astype(np.int64) % n
    x1, y1 = (x0 + 1) % n, (y0 + 1) % n
    top = tex[y0, x0] * (1 - ax) + tex[y0, x1] * ax
    bot = tex[y1, x0] * (1 - ax) + tex[y1, x1] * ax
    return top * (1 - ay) + bot * ay


# ----------------------------------------------------------------------------- scene


@dataclass
class _Hit:
    t: np.ndarray  # (N,) ray parameter (camera rays have unit z in the camera frame: t = depth)
    material: np.ndarray  # (N,) int
    s: np.ndarray  # (N,) surface coordinates, metres
    u: np.ndarray
    normal: np.ndarray  # (N, 3)


class Scene:
    """A room with furniture and a moving cylinder. Build with :func:`make_scene`.

    Materials: 0-5 room faces (x-, x+, y-, y+ walls, 5 = floor... see ``material_names``), then
    one per box, then the moving object. ``moving_id`` is the moving object's material id (or -1).
    """

    TEXELS_PER_M = 64.0

    def __init__(self, rng: np.random.Generator, n_boxes: int, moving_object: bool,
                 ceiling_rng: np.random.Generator | None = None):
        self.room_lo = np.array([-rng.uniform(2.5, 3.5), -rng.uniform(2.5, 3.0), 0.0])
        self.room_hi = np.array([rng.uniform(2.5, 3.5), rng.uniform(3.0, 4.5), rng.uniform(2.6, 3.2)])
        self.material_names = ["wall x-", "wall x+", "wall y-", "wall y+", "floor", "ceiling"]
        self.textures: list[np.ndarray | None] = [_make_texture(rng, 256, "wall") for _ in range(4)]
        # a textured ceiling draws from its own generator, so the rest of the room is the same with either ceiling
        ceiling = None if ceiling_rng is None else _make_texture(ceiling_rng, 256, "ceiling")
        self.textures += [_make_texture(rng, 256, "floor"), ceiling]
        self.ceiling_albedo = np.array([0.82, 0.82, 0.80])
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []
        for i in range(n_boxes):
            size = np.array([rng.uniform(0.5, 1.4), rng.uniform(0.4, 0.8), rng.uniform(0.4, 1.8)])
            side = i % 3  # left wall, right wall, far wall
            if side == 0:
                lo = np.array([self.room_lo[0] + 0.05, rng.uniform(-1.0, self.room_hi[1] - 1.5), 0.0])
                size = size[[1, 0, 2]]
            elif side == 1:
                lo = np.array([self.room_hi[0] - 0.05 - size[1], rng.uniform(-1.0, self.room_hi[1] - 1.5), 0.0])
                size = size[[1, 0, 2]]
            else:
                lo = np.array([rng.uniform(self.room_lo[0] + 0.8, self.room_hi[0] - 2.0),
                               self.room_hi[1] - 0.05 - size[1], 0.0])
            self.boxes.append((lo, lo + size))
            self.material_names.append(f"box {i}")
            self.textures.append(_make_texture(rng, 256, "wood" if rng.random() < 0.5 else "wall"))
        self.moving_id = -1
        if moving_object:
            self.moving_id = len(self.textures)
            self.material_names.append("moving object")
            self.textures.append(_make_texture(rng, 256, "person"))
            self.person_radius = 0.25
            self.person_height = rng.uniform(1.6, 1.85)
            self.person_y = rng.uniform(0.4, 1.0)
            self.person_amp = rng.uniform(0.9, 1.4)
            self.person_freq = rng.uniform(0.08, 0.12)  # Hz: about 0.5-1 m/s
            self.person_phase = rng.uniform(0, 2 * np.pi)
        self.light = np.array([0.0, self.room_lo[1] + 1.6, self.room_hi[2] - 0.35])

    # --------------------------------------------------------------------- moving object
    def person_centre(self, time_s: float) -> np.ndarray:
        """(x, y) of the moving cylinder's axis at ``time_s``."""
        x = self.person_amp * np.sin(2 * np.pi * self.person_freq * time_s + self.person_phase)
        return np.array([x, self.person_y])

    # --------------------------------------------------------------------- ray casting
    def intersect(self, o: np.ndarray, d: np.ndarray, time_s: float) -> _Hit:
        """Nearest hit of rays ``o + t d`` (o: (3,) or (N, 3), d: (N, 3), world frame) at ``time_s``."""
        n = d.shape[0]
        o = np.broadcast_to(o, d.shape)
        dd = np.where(np.abs(d) < 1e-12, 1e-12, d)
        # Room: the exit face of the box we are inside.
        t_face = np.where(dd > 0, (self.room_hi - o) / dd, (self.room_lo - o) / dd)  # Nx3
        axis = np.argmin(t_face, axis=1)
        t = t_face[np.arange(n), axis]
        positive = dd[np.arange(n), axis] > 0
        mat = np.where(axis == 2, np.where(positive, 5, 4), axis * 2 + positive)
        normal = np.zeros((n, 3))
        normal[np.arange(n), axis] = np.where(positive, -1.0, 1.0)
        origin = np.zeros((n, 3))  # texture origin per hit
        for b, (lo, hi) in enumerate(self.boxes):
            t1, t2 = (lo - o) / dd, (hi - o) / dd
            tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
            tn, tf = tmin.max(axis=1), tmax.min(axis=1)
            hit = (tn < tf) & (tn > _EPS) & (tn < t)
            if hit.any():
                ax = np.argmax(tmin[hit], axis=1)
                t[hit] = tn[hit]
                mat[hit] = 6 + b
                nrm = np.zeros((int(hit.sum()), 3))
                nrm[np.arange(len(ax)), ax] = -np.sign(dd[hit][np.arange(len(ax)), ax])
                normal[hit] = nrm
                origin[hit] = lo
                axis[hit] = ax
        cyl_angle = None
        if self.moving_id >= 0:
            c = self.person_centre(time_s)
            ox, oy = o[:, 0] - c[0], o[:, 1] - c[1]
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            bq = 2 * (ox * d[:, 0] + oy * d[:, 1])
            cq = ox**2 + oy**2 - self.person_radius**2
            disc = bq**2 - 4 * a * cq
            with np.errstate(invalid="ignore", divide="ignore"):
                tc = (-bq - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-12))
            z = o[:, 2] + tc * d[:, 2]
            side = (disc > 0) & (tc > _EPS) & (tc < t) & (z >= 0) & (z <= self.person_height)
            tcap = (self.person_height - o[:, 2]) / dd[:, 2]
            pc = o + tcap[:, None] * d
            cap = (d[:, 2] < 0) & (tcap > _EPS) & (tcap < np.where(side, tc, t)) & \
                  ((pc[:, 0] - c[0]) ** 2 + (pc[:, 1] - c[1]) ** 2 <= self.person_radius**2)
            side &= ~cap
            t[side], t[cap] = tc[side], tcap[cap]
            mat[side | cap] = self.moving_id
            p = o[side] + tc[side, None] * d[side]
            normal[side] = np.stack([p[:, 0] - c[0], p[:, 1] - c[1], np.zeros(len(p))], 1) / self.person_radius
            normal[cap] = [0.0, 0.0, 1.0]
            axis[side] = -1  # cylindrical coordinates
            axis[cap] = 2
            origin[side | cap] = [c[0], c[1], 0.0]
            cyl_angle = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]), side
        p = o + t[:, None] * d - origin
        s = np.where(axis == 0, p[:, 1], p[:, 0])
        u = np.where(axis == 2, p[:, 1], p[:, 2])
        if cyl_angle is not None:
            ang, side = cyl_angle
            s[side] = ang * self.person_radius
        return _Hit(t=t, material=mat, s=s, u=u, normal=normal)

    def shade(self, o: np.ndarray, d: np.ndarray, hit: _Hit) -> np.ndarray:
        """Albedo x view-independent Lambertian shading of a point light. Returns (N, 3) in [0, 1]."""
        n = hit.t.shape[0]
        albedo = np.empty((n, 3))
        for m in np.unique(hit.material):
            sel = hit.material == m
            tex = self.textures[m]
            albedo[sel] = (self.ceiling_albedo if tex is None
                           else _sample_texture(tex, hit.s[sel], hit.u[sel], self.TEXELS_PER_M))
        p = np.broadcast_to(o, d.shape) + hit.t[:, None] * d
        to_light = self.light - p
        dist = np.linalg.norm(to_light, axis=1, keepdims=True)
        lambert = np.clip((hit.normal * to_light).sum(1, keepdims=True) / np.maximum(dist, 1e-9), 0, 1)
        shading = 0.4 + 0.7 * lambert / (1 + 0.03 * dist**2)
        return np.clip(albedo * shading, 0, 1)

    def render(self, T_world_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], time_s: float,
               supersample: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one view.

        Args:
            T_world_cam: (4, 4) camera-to-world pose (OpenCV camera frame).
            K: (3, 3) intrinsics; size: ``(H, W)``; time_s: scene time (moves the moving object).
            supersample: s x s rays per pixel averaged for the colour (anti-aliasing); depth and ids
                come from the ray through the pixel centre, so they never mix two surfaces.

        Returns:
            rgb (H, W, 3) uint8, depth (H, W) float32 metres (z in the camera frame), ids (H, W) int32
            material ids (``ids == scene.moving_id`` is the moving-object mask).
        """
        h, w = size
        Kinv = np.linalg.inv(K)
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]

        def rays(offsets: np.ndarray) -> np.ndarray:
            v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
            pts = []
            for du, dv in offsets:
                pts.append(np.stack([u + du, v + dv, np.ones_like(u)], -1).reshape(-1, 3))
            pix = np.concatenate(pts, 0)
            return (pix @ Kinv.T) @ R.T  # rays with unit camera-z, in the world frame

        centre = rays(np.zeros((1, 2)))
        hit = self.intersect(c, centre, time_s)
        depth = hit.t.reshape(h, w).astype(np.float32)
        ids = hit.material.reshape(h, w).astype(np.int32)
        if supersample > 1:
            g = (np.arange(supersample) + 0.5) / supersample - 0.5
            offs = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
            dsub = rays(offs)
            col = self.shade(c, dsub, self.intersect(c, dsub, time_s)).reshape(len(offs), h, w, 3).mean(0)
        else:
            col = self.shade(c, centre, hit).reshape(h, w, 3)
        rgb = np.round(col * 255).astype(np.uint8)
        return rgb, depth, ids

    def lidar_sweep(self, T_world_lidar: np.ndarray, time_s: float, cfg: LidarConfig,
                    rng: np.random.Generator | None = None) -> np.ndarray:
        """One instantaneous 360-degree sweep. Returns (N, 3) points in the LiDAR frame (x fwd, z up)."""
        elev = np.radians(np.linspace(cfg.elevation_deg[0], cfg.elevation_deg[1], cfg.beams))
        azim = np.radians(np.arange(0.0, 360.0, cfg.azimuth_step_deg))
        e, a = np.meshgrid(elev, azim, indexing="ij")
        dirs_l = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
        R, c = T_world_lidar[:3, :3], T_world_lidar[:3, 3]
        hit = self.intersect(c, dirs_l @ R.T, time_s)
        r = hit.t.copy()
        if cfg.range_noise > 0:
            if rng is None:
                raise ValueError("lidar_sweep: range_noise > 0 needs an rng")
            r = r + rng.normal(0, cfg.range_noise, size=r.shape)
        keep = (r > 0.05) & (r < cfg.max_range) & (cfg.see_ceiling | (hit.material != CEILING_ID))
        return dirs_l[keep] * r[keep, None]


def _ceiling_rng(seed: int, ceiling: str) -> np.random.Generator | None:
    if ceiling not in CEILINGS:
        raise ValueError(f"ceiling: expected one of {CEILINGS}, got {ceiling!r}")
    return np.random.default_rng([seed, 7]) if ceiling == "textured" else None


def make_scene(seed: int, n_boxes: int = 4, moving_object: bool = True, ceiling: str = "plain") -> Scene:
    """A random room, deterministic in ``seed``; ``ceiling`` one of :data:`CEILINGS`."""
    return Scene(np.random.default_rng(seed), n_boxes=n_boxes, moving_object=moving_object,
                 ceiling_rng=_ceiling_rng(seed, ceiling))


# ----------------------------------------------------------------------------- camera motion


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


class _Trajectory:
    """Smooth handheld-like motion: sums of sinusoids in position and yaw / pitch / roll."""

    # Camera axes in the world at rest: x_c -> +x, y_c -> -z (down), z_c -> +y (forward).
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

    def __init__(self, rng: np.random.Generator, scene: Scene, speed: float = 1.0):
        self.speed = speed
        self.centre = np.array([0.0, scene.room_lo[1] + 1.3, rng.uniform(1.2, 1.5)])
        self.pos_terms = [(rng.uniform(0.2, 0.4, 3) * [1.0, 0.8, 0.3], rng.uniform(0.08, 0.3, 3),
                           rng.uniform(0, 2 * np.pi, 3))
                          for _ in range(2)]
        self.yaw = (np.radians(rng.uniform(25, 40)), rng.uniform(0.06, 0.12), rng.uniform(0, 2 * np.pi))
        self.pitch = (np.radians(rng.uniform(15, 25)), rng.uniform(0.08, 0.15), rng.uniform(0, 2 * np.pi))
        self.pitch0 = np.radians(rng.uniform(0, 10))
        self.roll = (np.radians(rng.uniform(3, 8)), rng.uniform(0.15, 0.3), rng.uniform(0, 2 * np.pi))

    def __call__(self, time_s: float) -> np.ndarray:
        time_s = time_s * self.speed
        p = self.centre.copy()
        for amp, freq, phase in self.pos_terms:
            p += amp * np.sin(2 * np.pi * freq * time_s + phase)
        ang = [a * np.sin(2 * np.pi * f * time_s + ph) for a, f, ph in (self.yaw, self.pitch, self.roll)]
        yaw, pitch, roll = ang[0], self.pitch0 + ang[1], ang[2]
        T = np.eye(4)
        T[:3, :3] = _rot(2, yaw) @ self.R0 @ _rot(0, pitch) @ _rot(2, roll)
        T[:3, 3] = p
        return T


def make_world(seed: int, n_boxes: int = 4, moving_object: bool = True, motion_speed: float = 2.0,
               ceiling: str = "plain"):
    """The scene and the camera trajectory of :func:`generate_sequence` with this seed.

    ``motion_speed`` scales the camera's time (2.0: a few centimetres and degrees between frames at
    10 fps, like handheld video subsampled as the paper subsamples NYUv2, see ``benchmarks/README.md``;
    the moving object keeps its own speed). ``ceiling``: :data:`CEILINGS` (the rest of the room, the
    trajectory and the LiDAR scan are the same with either).

    Returns:
        ``(scene, trajectory)`` where ``trajectory(time_s) -> (4, 4) T_world_cam`` is defined at any
        time (also between frames, e.g. for LiDAR sweeps or a higher frame rate).
    """
    rng = np.random.default_rng(seed)
    scene = Scene(rng, n_boxes=n_boxes, moving_object=moving_object, ceiling_rng=_ceiling_rng(seed, ceiling))
    return scene, _Trajectory(rng, scene, speed=motion_speed)


# ----------------------------------------------------------------------------- sequences


@dataclass
class SyntheticSequence:
    """A rendered sequence in memory (NumPy, I/O conventions)."""

    rgb: np.ndarray  # (N, H, W, 3) uint8
    sparse: np.ndarray  # (N, H, W) float32 metres, 0 = none
    gt: np.ndarray  # (N, H, W) float32 metres, dense
    poses: np.ndarray  # (N, 4, 4) T_world_cam
    K: np.ndarray  # (3, 3)
    T_cam_lidar: np.ndarray  # (4, 4)
    moving_mask: np.ndarray  # (N, H, W) bool, pixels of the moving object
    ceiling_mask: np.ndarray  # (N, H, W) bool, pixels of the ceiling
    timestamps: np.ndarray  # (N,) seconds
    config: SynthConfig


def _check_config(cfg: SynthConfig) -> None:
    if cfg.width < 8 or cfg.height < 8:
        raise ValueError(f"size: expected at least 8x8 pixels, got {cfg.width}x{cfg.height}")
    if cfg.frames < 1:
        raise ValueError(f"frames: expected >= 1, got {cfg.frames}")
    if not 10 <= cfg.hfov_deg <= 150:
        raise ValueError(f"hfov_deg: expected 10..150 degrees, got {cfg.hfov_deg}")
    if cfg.supersample < 1 or cfg.lidar.beams < 1 or cfg.lidar.sweeps < 1 or cfg.lidar.azimuth_step_deg <= 0:
        raise ValueError("supersample, lidar.beams, lidar.sweeps must be >= 1 and azimuth_step_deg > 0")


def generate_sequence(cfg: SynthConfig | None = None, **overrides) -> SyntheticSequence:
    """Render a sequence in memory. ``overrides`` replace fields of ``cfg`` (e.g. ``frames=5``)."""
    cfg = SynthConfig(**{**asdict(cfg or SynthConfig()), **overrides})
    if isinstance(cfg.lidar, dict):
        cfg.lidar = LidarConfig(**cfg.lidar)
    _check_config(cfg)
    scene, traj = make_world(cfg.seed, cfg.n_boxes, cfg.moving_object, cfg.motion_speed, cfg.ceiling)
    noise_rng = np.random.default_rng([cfg.seed, 1])
    K = intrinsics_for(cfg.width, cfg.height, cfg.hfov_deg)
    T_cam_lidar = np.asarray(cfg.lidar.T_cam_lidar, dtype=np.float64)
    size = (cfg.height, cfg.width)
    out = {k: [] for k in ("rgb", "sparse", "gt", "poses", "moving", "ceiling")}
    times = np.arange(cfg.frames) / cfg.fps
    for i, t in enumerate(times):
        T_wc = traj(t)
        rgb, depth, ids = scene.render(T_wc, K, size, t, cfg.supersample)
        sweeps, T_ref = [], []
        T_wl = T_wc @ T_cam_lidar
        for k in range(cfg.lidar.sweeps):  # earlier sweeps, expressed in this frame's LiDAR frame
            tk = (i * cfg.lidar.rate_hz / cfg.fps - k) / cfg.lidar.rate_hz  # == times[i - k] when rates match
            T_wl_k = T_wl if k == 0 else traj(tk) @ T_cam_lidar
            sweeps.append(scene.lidar_sweep(T_wl_k, tk, cfg.lidar, noise_rng))
            T_ref.append(np.eye(4) if k == 0 else np.linalg.inv(T_wl) @ T_wl_k)
        pts = accumulate_sweeps(sweeps, T_ref)
        sparse = lidar_to_sparse_depth(pts, T_cam_lidar, K, size)
        for key, val in zip(out, (rgb, sparse, depth, T_wc, ids == scene.moving_id, ids == CEILING_ID)):
            out[key].append(val)
    return SyntheticSequence(
        rgb=np.stack(out["rgb"]), sparse=np.stack(out["sparse"]), gt=np.stack(out["gt"]), poses=np.stack(out["poses"]),
        K=K, T_cam_lidar=T_cam_lidar, moving_mask=np.stack(out["moving"]), ceiling_mask=np.stack(out["ceiling"]),
        timestamps=times, config=cfg,
    )


def write_synthetic(out: str | Path, cfg: SynthConfig | None = None, **overrides) -> Path:
    """Render a sequence and write it as a sequence folder at ``out`` (plus ``meta.json``)."""
    t0 = time.perf_counter()
    seq = generate_sequence(cfg, **overrides)
    render_s = time.perf_counter() - t0
    out = Path(out)
    with SequenceWriter(out, seq.K) as w:
        for i in range(len(seq.rgb)):
            w.add(seq.rgb[i], seq.sparse[i], gt=seq.gt[i], pose=seq.poses[i], timestamp=seq.timestamps[i])
    meta = {"generator": "selfdeco_lite.synthetic", "config": asdict(seq.config),
            "T_cam_lidar": seq.T_cam_lidar.tolist(), "render_seconds": round(render_s, 3),
            "sparse_density": float((seq.sparse > 0).mean())}
    with atomic_write(out / "meta.json") as tmp:
        tmp.write_text(json.dumps(meta, indent=2))
    return out


def write_synthetic_dataset(root: str | Path, n_sequences: int, seed: int = 0, **overrides) -> list[Path]:
    """Write ``n_sequences`` sequence folders ``root/seq_000``, ... with seeds ``seed, seed+1, ...``."""
    return [write_synthetic(Path(root) / f"seq_{i:03d}", seed=seed + i, **overrides) for i in range(n_sequences)]
