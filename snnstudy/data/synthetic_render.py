"""The two cameras of the synthetic rig (part of :mod:`.synthetic`, the embedded dataset).

Perspective pinhole cameras looking along +z render the body's capsules with a z-buffer. The
event camera renders the shaded scene finely in time and turns log-intensity changes into
events (per-pixel threshold mismatch, refractory period, background-activity noise); the
depth camera renders metric depth (uint16 mm, 0 = no return) with range-dependent noise, edge
and dropout holes and a maximum range. :func:`_generate_one` makes one recording.

As in :mod:`.synthetic_body`, a change to the output must come with a new
``synthetic.GENERATOR_VERSION``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .synthetic_body import _body_capsules
from .types import EVENT_DTYPE

# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

_LIGHT = np.array([0.35, 0.6, -1.0]) / np.linalg.norm([0.35, 0.6, -1.0])


@dataclass
class _Camera:
    width: int
    height: int
    fov_deg: float
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.f = (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        self.cx, self.cy = (self.width - 1) / 2, (self.height - 1) / 2
        self.u, self.v = np.meshgrid(
            np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32)
        )

    def project(self, p):
        q = p - self.offset
        z = q[..., 2]
        return self.cx + self.f * q[..., 0] / z, self.cy - self.f * q[..., 1] / z, z


def _wall_texture(cam: _Camera, rng) -> np.ndarray:
    """A static, smoothly patterned wall (its edges against the body make events)."""
    img = np.full((cam.height, cam.width), 0.45, np.float32)
    for _ in range(6):
        fx, fy = rng.uniform(0.02, 0.12, 2)
        img += 0.08 * np.sin(fx * cam.u * 128 / cam.width + fy * cam.v * 128 / cam.width + rng.uniform(0, 6.3))
    return np.clip(img, 0.1, 0.9)


def _render(cam: _Camera, ends, radii, albedo, wall_z, wall_img, shade=True):
    """Depth (H, W) metres and intensity (H, W) of one instant."""
    depth = np.full((cam.height, cam.width), wall_z, np.float32)
    inten = wall_img.copy() if shade else None
    pu, pv, pz = cam.project(ends)  # (n, 2)
    for i in range(len(radii)):
        ax, ay, az = pu[i, 0], pv[i, 0], pz[i, 0]
        bx, by, bz = pu[i, 1], pv[i, 1], pz[i, 1]
        rpix = cam.f * radii[i] / min(az, bz)
        x0 = max(int(min(ax, bx) - rpix) - 1, 0)
        x1 = min(int(max(ax, bx) + rpix) + 2, cam.width)
        y0 = max(int(min(ay, by) - rpix) - 1, 0)
        y1 = min(int(max(ay, by) + rpix) + 2, cam.height)
        if x0 >= x1 or y0 >= y1:
            continue
        qu = cam.u[y0:y1, x0:x1] - ax
        qv = cam.v[y0:y1, x0:x1] - ay
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        s = np.clip((qu * dx + qv * dy) / ll, 0, 1) if ll > 1e-9 else np.zeros_like(qu)
        ou, ov = qu - s * dx, qv - s * dy
        z_axis = az + s * (bz - az)
        r_img = cam.f * radii[i] / z_axis
        rho2 = (ou * ou + ov * ov) / (r_img * r_img)
        inside = rho2 < 1.0
        if not inside.any():
            continue
        hgt = np.sqrt(np.maximum(1.0 - rho2, 0.0))
        z_surf = z_axis - radii[i] * hgt
        sub = depth[y0:y1, x0:x1]
        win = inside & (z_surf < sub)
        sub[win] = z_surf[win]
        if shade:
            nx, ny = ou / r_img, -ov / r_img
            lam = np.maximum(nx * _LIGHT[0] + ny * _LIGHT[1] - hgt * _LIGHT[2], 0.0)
            # A faint band pattern along the limb, like folds of clothing.
            band = 1.0 + 0.12 * np.sin(s * 9.0 + i)
            shaded = albedo[i] * band * (0.25 + 0.75 * lam)
            inten[y0:y1, x0:x1][win] = shaded[win]
    return depth, inten


# --------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------


def _simulate_events(frames_logi, times_us, c_on, c_off, refractory_us, noise_rate_hz, duration_us, rng):
    """Log-intensity threshold crossings between successive renders -> sorted events."""
    ref = frames_logi[0].copy()
    last_t = np.full(ref.shape, -(10**12), np.int64)
    chunks = []
    prev = frames_logi[0]
    for k in range(1, len(frames_logi)):
        cur = frames_logi[k]
        t0, t1 = times_us[k - 1], times_us[k]
        diff = cur - ref
        n_on = np.floor(np.maximum(diff, 0) / c_on).astype(np.int64)
        n_off = np.floor(np.maximum(-diff, 0) / c_off).astype(np.int64)
        for n, c, sign, pol in ((n_on, c_on, 1.0, 1), (n_off, c_off, -1.0, 0)):
            ys, xs = np.nonzero(n)
            if len(ys) == 0:
                continue
            cnt = n[ys, xs]
            step = sign * c[ys, xs]
            start, stop = prev[ys, xs], cur[ys, xs]
            span = np.where(np.abs(stop - start) > 1e-9, stop - start, 1e-9)
            base = ref[ys, xs]
            for i in range(1, int(cnt.max()) + 1):
                m = cnt >= i
                level = base[m] + i * step[m]
                frac = np.clip((level - start[m]) / span[m], 0.0, 1.0)
                t = (t0 + frac * (t1 - t0)).astype(np.int64)
                yy, xx = ys[m], xs[m]
                ok = t - last_t[yy, xx] >= refractory_us
                if ok.any():
                    last_t[yy[ok], xx[ok]] = t[ok]
                    e = np.empty(int(ok.sum()), EVENT_DTYPE)
                    e["x"], e["y"], e["t"], e["p"] = xx[ok], yy[ok], t[ok], pol
                    chunks.append(e)
            ref[ys, xs] = base + cnt * step
        prev = cur
    h, w = ref.shape
    n_noise = rng.poisson(noise_rate_hz * h * w * duration_us * 1e-6)
    noise = np.empty(n_noise, EVENT_DTYPE)
    noise["x"] = rng.integers(0, w, n_noise)
    noise["y"] = rng.integers(0, h, n_noise)
    noise["t"] = rng.integers(0, duration_us, n_noise)
    noise["p"] = rng.integers(0, 2, n_noise)
    chunks.append(noise)
    ev = np.concatenate(chunks)
    return ev[np.argsort(ev["t"], kind="stable")]


def _depth_sensor(depth_m, cfg, rng):
    """Metric depth -> uint16 millimetres with noise, holes and a range limit; ``cfg``: the
    SyntheticConfig (its depth_* fields)."""
    z = depth_m.astype(np.float64)
    z = z + rng.normal(0, 1, z.shape) * cfg.depth_noise * z * z
    mm = np.round(z * 1000.0)
    holes = rng.random(z.shape) < cfg.depth_dropout
    # Depth edges lose returns (the projector's shadow beside a foreground object).
    gx = np.abs(np.diff(depth_m, axis=1, prepend=depth_m[:, :1]))
    gy = np.abs(np.diff(depth_m, axis=0, prepend=depth_m[:1]))
    edge = (gx > 0.12) | (gy > 0.12)
    holes |= edge & (rng.random(z.shape) < 0.6)
    # A few speckle blobs per frame.
    h, w = z.shape
    for _ in range(rng.poisson(2)):
        cy, cx, r = rng.integers(0, h), rng.integers(0, w), rng.uniform(1, 4)
        yy, xx = np.ogrid[:h, :w]
        holes |= (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
    mm[holes | (mm > cfg.depth_range_mm) | (mm < 200)] = 0
    return mm.astype(np.uint16)


# --------------------------------------------------------------------------------------------
# One recording
# --------------------------------------------------------------------------------------------


def _generate_one(args):
    """One recording, a pure function of (cfg, index): safe to run in any worker."""
    cfg, subj, label, subject, trial, seed_seq, mismatch = args
    rng = np.random.default_rng(seed_seq)
    name = cfg.classes[label]
    duration_s = cfg.duration_ms / 1000.0
    duration_us = int(round(cfg.duration_ms * 1000))
    length = duration_s * rng.uniform(0.7, 0.95) / max(subj.speed, 1.0) ** 0.5
    start = rng.uniform(0, max(duration_s - length, 1e-6))
    ev_cam = _Camera(*cfg.event_sensor_size, fov_deg=62.0)
    dp_cam = _Camera(*cfg.depth_sensor_size, fov_deg=70.0, offset=np.array([cfg.baseline_m, 0.0, 0.0]))
    scene_rng = np.random.default_rng([cfg.seed, subject, 17])  # the room is fixed per subject
    wall_ev = _wall_texture(ev_cam, scene_rng)
    gain = rng.uniform(0.8, 1.2)  # trial lighting

    n_render = int(round(duration_s * cfg.render_hz)) + 1
    t_render = np.linspace(0.0, duration_s, n_render)
    # Every recording has the same number of frames; the depth camera's trigger skew (< 2 ms)
    # keeps the last one inside the recording.
    n_frames = max(int(duration_s * cfg.fps), 1)
    depth_t_us = np.round(np.arange(n_frames) * 1e6 / cfg.fps).astype(np.int64) + int(rng.integers(0, 2000))
    t_all = np.concatenate([t_render, depth_t_us / 1e6])
    ends, radii, albedo = _body_capsules(name, t_all, start, length, subj, rng)

    logi = np.empty((n_render, cfg.event_sensor_size[1], cfg.event_sensor_size[0]), np.float32)
    for k in range(n_render):
        _, inten = _render(ev_cam, ends[k], radii, albedo, subj.wall_distance, wall_ev)
        logi[k] = np.log(gain * inten + 0.02)
    c_on, c_off = mismatch
    times_us = np.round(t_render * 1e6).astype(np.int64)
    events = _simulate_events(
        logi, times_us, c_on, c_off, cfg.refractory_us, cfg.noise_rate_hz, duration_us, rng
    )
    frames = np.empty((len(depth_t_us), cfg.depth_sensor_size[1], cfg.depth_sensor_size[0]), np.uint16)
    for j in range(len(depth_t_us)):
        dm, _ = _render(dp_cam, ends[n_render + j], radii, albedo, subj.wall_distance, None, shade=False)
        frames[j] = _depth_sensor(dm, cfg, rng)
    return events, frames, depth_t_us
