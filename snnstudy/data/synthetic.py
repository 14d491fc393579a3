"""The embedded default dataset: synchronized event + depth recordings of a synthetic body.

It imitates the paper's rig (an event camera beside a depth camera) so the whole pipeline can
be trained and studied without a download. An articulated 3-D body (capsules for torso, head,
legs and two two-segment arms, spheres for the hands) performs gestures named in the DVS-Gesture /
UTD-MHAD vocabulary. Two cameras render it:

* the event camera renders the shaded scene finely in time and turns log-intensity changes into
  events (per-pixel threshold mismatch, refractory period, background-activity noise);
* the depth camera renders metric depth at 30 fps (uint16 mm, 0 = no return) with range-dependent
  noise, edge and dropout holes and a maximum range.

Everything is a pure function of the config and its seed, recording by recording; results are
cached in the sample store (data/store.py), one entry per recording, so a damaged entry is
regenerated alone and an interrupted generation resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .store import STORE_VERSION, SampleStore
from .types import EVENT_DTYPE, Recording

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1

GESTURES = (
    "right_hand_wave",
    "left_hand_wave",
    "hand_clapping",
    "right_arm_clockwise",
    "right_arm_counter_clockwise",
    "swipe_left",
    "swipe_right",
    "push",
    "arm_cross",
    "throw",
)


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that changes the generated data (and so the cache key)."""

    seed: int = 0
    n_subjects: int = 6
    trials: int = 5
    classes: tuple[str, ...] = GESTURES
    duration_ms: float = 1500.0
    event_sensor_size: tuple[int, int] = (128, 128)  # (width, height)
    depth_sensor_size: tuple[int, int] = (160, 120)  # (width, height)
    fps: float = 30.0
    render_hz: float = 500.0
    contrast: float = 0.2
    contrast_mismatch: float = 0.04
    refractory_us: int = 1000
    noise_rate_hz: float = 0.2
    depth_noise: float = 0.0006 # sigma = depth_noise * z^2 (metres)
    depth_dropout: float = 0.02
    depth_range_mm: int = 4000
    baseline_m: float = 0.06

    def __post_init__(self):
        unknown = sorted(set(self.classes) - set(GESTURES))
        if unknown:
            raise ValueError(
                f"data.classes: unknown gesture(s) {unknown}; the synthetic body knows {list(GESTURES)}"
            )
        if self.n_subjects < 2 or self.trials < 1:
            raise ValueError("data.n_subjects must be >= 2 and data.trials >= 1")

    def key(self) -> str:
        blob = json.dumps({"v": GENERATOR_VERSION, "store": STORE_VERSION, **dataclasses.asdict(self)},
                          sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


# --------------------------------------------------------------------------------------------
# Body and gestures. Body frame: metres, x to the camera's right (the subject's LEFT, since the
# subject faces the camera), y up, z away from the camera; origin at the pelvis.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Subject:
    height: float  # scale of the skeleton (1.0 ~ 1.75 m person)
    x: float  # lateral position, metres
    distance: float  # pelvis distance from the event camera, metres
    speed: float  # tempo factor
    amplitude: float  # gesture size factor
    shirt: float  # albedos
    pants: float
    skin: float
    wall_distance: float


def _sample_subject(rng: np.random.Generator) -> Subject:
    return Subject(
        height=rng.uniform(0.85, 1.12),
        x=rng.uniform(-0.25, 0.25),
        distance=rng.uniform(1.7, 2.4),
        speed=rng.uniform(0.8, 1.25),
        amplitude=rng.uniform(0.8, 1.2),
        shirt=rng.uniform(0.15, 0.6),
        pants=rng.uniform(0.1, 0.35),
        skin=rng.uniform(0.55, 0.85),
        wall_distance=rng.uniform(3.2, 4.4),
    )


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keyframes(g, times, poses):
    """Piecewise smoothstep interpolation of poses (P, 3) at normalised gesture time g (K,)."""
    out = np.repeat(poses[:1], len(g), axis=0).astype(float)
    for i in range(1, len(times)):
        w = _smoothstep((g - times[i - 1]) / (times[i] - times[i - 1]))[:, None]
        out = out + w * (poses[i] - poses[i - 1])
    return out


def _hand_paths(name, t, start, length, subj: Subject, rng):
    """Target positions of the right and left hand (K, 3) in body coordinates (unit height)."""
    a = subj.amplitude * rng.uniform(0.9, 1.1)
    g = (t - start) / length  # normalised gesture time; outside [0, 1] the hands rest
    rest_r = np.array([-0.24, -0.02, -0.05])
    rest_l = np.array([0.24, -0.02, -0.05])
    env = (_smoothstep(g / 0.15) * _smoothstep((1.0 - g) / 0.15))[:, None]
    phase = rng.uniform(0, 2 * np.pi)
    tau = np.clip(t - start, 0, length)
    freq = {"wave": 1.8, "clap": 2.0, "circle": 1.1}
    right, left = np.repeat(rest_r[None], len(t), 0), np.repeat(rest_l[None], len(t), 0)

    def periodic(path, rest):
        return rest + env * (path - rest)

    if name in ("right_hand_wave", "left_hand_wave"):
        w = 2 * np.pi * freq["wave"] * subj.speed * tau + phase
        path = np.stack(
            [-0.30 + 0.11 * a * np.sin(w), 0.70 + 0.015 * np.sin(2 * w), -0.08 + 0 * w], axis=1
        )
        if name == "right_hand_wave":
            right = periodic(path, rest_r)
        else:
            left = periodic(path * np.array([-1, 1, 1]), rest_l)
    elif name == "hand_clapping":
        w = 2 * np.pi * freq["clap"] * subj.speed * tau + phase
        sep = 0.045 + 0.14 * a * 0.5 * (1 + np.cos(w))
        centre = np.array([0.0, 0.30, -0.32])
        right = periodic(centre + sep[:, None] * np.array([-1.0, 0, 0]), rest_r)
        left = periodic(centre + sep[:, None] * np.array([1.0, 0, 0]), rest_l)
    elif name in ("right_arm_clockwise", "right_arm_counter_clockwise"):
        # Clockwise as the camera sees it: the angle decreases in (x right, y up).
        sign = -1.0 if name == "right_arm_clockwise" else 1.0
        th = phase + sign * 2 * np.pi * freq["circle"] * subj.speed * tau
        r = 0.20 * a
        path = np.stack([-0.33 + r * np.cos(th), 0.42 + r * np.sin(th), -0.22 + 0 * th], axis=1)
        right = periodic(path, rest_r)
    elif name in ("swipe_left", "swipe_right"):
        # The right arm sweeps across the chest, to the subject's left (+x) or right (-x).
        far, near = np.array([-0.48, 0.32, -0.25]), np.array([0.16 * a, 0.30, -0.30])
        a0, a1 = (far, near) if name == "swipe_left" else (near, far)
        right = _keyframes(g, [0.0, 0.3, 0.62, 0.72, 1.0], np.stack([rest_r, a0, a1, a1, rest_r]))
    elif name == "push":
        chest_r, chest_l = np.array([-0.14, 0.36, -0.14]), np.array([0.14, 0.36, -0.14])
        out = np.array([0.0, 0.02, -0.38 * a])
        keys = [0.0, 0.28, 0.5, 0.72, 1.0]
        right = _keyframes(g, keys, np.stack([rest_r, chest_r, chest_r + out, chest_r, rest_r]))
        left = _keyframes(g, keys, np.stack([rest_l, chest_l, chest_l + out, chest_l, rest_l]))
    elif name == "arm_cross":
        cross_r, cross_l = np.array([0.13, 0.38, -0.16]), np.array([-0.13, 0.33, -0.20])
        keys = [0.0, 0.35, 0.65, 1.0]
        right = _keyframes(g, keys, np.stack([rest_r, cross_r, cross_r, rest_r]))
        left = _keyframes(g, keys, np.stack([rest_l, cross_l, cross_l, rest_l]))
    elif name == "throw":
        back = np.array([-0.26, 0.66, 0.16])
        release = np.array([-0.18, 0.48, -0.50 * a])
        right = _keyframes(
            g, [0.0, 0.4, 0.55, 0.75, 1.0], np.stack([rest_r, back, release, release * 0.6 + rest_r * 0.4, rest_r])
        )
    else:  # pragma: no cover - guarded by SyntheticConfig
        raise ValueError(name)
    return right, left


def _smooth_noise(rng, t, scale, hz):
    """Band-limited random drift (K, 3): a few random sinusoids."""
    out = np.zeros((len(t), 3))
    for _ in range(3):
        f = rng.uniform(0.3, hz)
        out += np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 3)) * rng.uniform(0.3, 1.0, 3)
    return out * scale / 3.0


def _ik(shoulder, hand, upper, fore, pole):
    """Two-bone inverse kinematics: the elbow (K, 3), the hand clamped to the reach."""
    d = hand - shoulder
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    direction = d / np.maximum(dist, 1e-9)
    dist = np.clip(dist, abs(upper - fore) + 1e-3, upper + fore - 1e-3)
    hand = shoulder + direction * dist
    cos_a = (upper**2 + dist**2 - fore**2) / (2 * upper * dist)
    along = upper * cos_a
    perp = upper * np.sqrt(np.maximum(1 - cos_a**2, 0))
    p = pole - np.sum(pole * direction, axis=1, keepdims=True) * direction
    p = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
    return shoulder + direction * along + p * perp, hand


def _body_capsules(name, t, start, length, subj: Subject, rng):
    """Capsules (K, n, 2, 3) world endpoints, radii (n,), albedos (n,) over render times t."""
    h = subj.height
    right_t, left_t = _hand_paths(name, t, start, length, subj, rng)
    sway = _smooth_noise(rng, t, 0.015, 0.6) * np.array([1.0, 0.3, 0.6])
    right_t = right_t + _smooth_noise(rng, t, 0.012, 1.5)
    left_t = left_t + _smooth_noise(rng, t, 0.012, 1.5)
    k = len(t)

    def rep(p):
        return np.repeat(np.asarray(p, float)[None], k, 0)

    pelvis = rep([0, 0, 0])
    neck = rep([0, 0.5, 0]) + sway
    head = neck + rep([0, 0.13, 0]) + _smooth_noise(rng, t, 0.01, 1.0)
    sh_r, sh_l = neck + rep([-0.19, -0.05, 0]), neck + rep([0.19, -0.05, 0])
    upper, fore = 0.29, 0.27
    el_r, hd_r = _ik(sh_r, right_t, upper, fore, rep([-0.6, -1.0, 0.35]))
    el_l, hd_l = _ik(sh_l, left_t, upper, fore, rep([0.6, -1.0, 0.35]))
    hip_r, hip_l = rep([-0.09, 0, 0]), rep([0.09, 0, 0])
    knee_r, knee_l = rep([-0.1, -0.45, -0.02]), rep([0.1, -0.45, -0.02])
    foot_r, foot_l = rep([-0.11, -0.9, 0]), rep([0.11, -0.9, 0])
    segs = [
        (pelvis, neck, 0.15, subj.shirt),
        (sh_r, sh_l, 0.07, subj.shirt),
        (head, head, 0.105, subj.skin),
        (sh_r, el_r, 0.048, subj.shirt),
        (el_r, hd_r, 0.04, subj.skin),
        (hd_r, hd_r, 0.05, subj.skin),
        (sh_l, el_l, 0.048, subj.shirt),
        (el_l, hd_l, 0.04, subj.skin),
        (hd_l, hd_l, 0.05, subj.skin),
        (hip_r, knee_r, 0.07, subj.pants),
        (knee_r, foot_r, 0.06, subj.pants),
        (hip_l, knee_l, 0.07, subj.pants),
        (knee_l, foot_l, 0.06, subj.pants),
    ]
    ends = np.stack([np.stack([a, b], axis=1) for a, b, _, _ in segs], axis=1) * h  # (K, n, 2, 3)
    origin = np.array([subj.x, -0.25, subj.distance])
    ends = ends + origin
    radii = np.array([r for *_, r, _ in segs]) * h
    albedo = np.array([al for *_, al in segs])
    return ends, radii, albedo


# --------------------------------------------------------------------------------------------
# Rendering: perspective pinhole cameras looking along +z, capsules with a z-buffer.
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


def _depth_sensor(depth_m, cfg: SyntheticConfig, rng):
    """Metric depth -> uint16 millimetres with noise, holes and a range limit."""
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


def _jobs(cfg: SyntheticConfig):
    root = np.random.default_rng(cfg.seed)
    subjects = [_sample_subject(root) for _ in range(cfg.n_subjects)]
    w, h = cfg.event_sensor_size
    sensor_rng = np.random.default_rng([cfg.seed, 99])  # one event sensor: fixed mismatch
    c_on = (cfg.contrast * (1 + cfg.contrast_mismatch * sensor_rng.standard_normal((h, w)))).astype(np.float32)
    c_off = (cfg.contrast * (1 + cfg.contrast_mismatch * sensor_rng.standard_normal((h, w)))).astype(np.float32)
    c_on, c_off = np.maximum(c_on, 0.05), np.maximum(c_off, 0.05)
    seeds = np.random.SeedSequence(cfg.seed).spawn(cfg.n_subjects * len(cfg.classes) * cfg.trials)
    jobs, i = [], 0
    for s in range(cfg.n_subjects):
        for label in range(len(cfg.classes)):
            for trial in range(cfg.trials):
                jobs.append((cfg, subjects[s], label, s, trial, seeds[i], (c_on, c_off)))
                i += 1
    return jobs


def _store(cfg: SyntheticConfig, cache_dir: Path) -> SampleStore:
    identity = {"synthetic": dataclasses.asdict(cfg), "generator": GENERATOR_VERSION}
    return SampleStore(Path(cache_dir).expanduser() / f"synthetic-{cfg.key()}.h5", identity)


def _entry_name(i: int) -> str:
    return f"{i:05d}"


def _stored(cfg: SyntheticConfig, job, result):
    events, frames, depth_t_us = result
    _, _, label, subject, trial, _, _ = job
    attrs = {"label": int(label), "subject": int(subject), "trial": int(trial),
             "duration_us": int(round(cfg.duration_ms * 1000)), "event_size": list(cfg.event_sensor_size),
             "fps": float(cfg.fps)}
    return [(attrs, {"events": events, "depth": frames, "depth_t_us": depth_t_us})]


def _producer(cfg: SyntheticConfig, workers: int | None, progress: bool):
    """Generates the recordings the store lacks, in order, handing each over as it is done."""

    def produce(todo: list[str]):
        jobs = _jobs(cfg)
        want = [(name, jobs[int(name)]) for name in todo]
        n_workers = max(1, min(workers or os.cpu_count() or 1, len(want)))
        from snnstudy.progress import bar as progress_bar

        log.info("generating %d synthetic recordings with %d process(es)", len(want), n_workers)
        with progress_bar(total=len(want), desc="generating synthetic gestures", unit="rec", disable=not progress,
                          lines=10) as bar:  # off a terminal: a line per 10%
            if n_workers > 1:
                with mp.get_context("spawn").Pool(n_workers) as pool:
                    results = pool.imap(_generate_one, [job for _, job in want], chunksize=1)
                    for (name, job), result in zip(want, results, strict=True):
                        yield name, _stored(cfg, job, result)
                        bar.update()
            else:
                for name, job in want:
                    yield name, _stored(cfg, job, _generate_one(job))
                    bar.update()

    return produce


def recordings(cfg: SyntheticConfig, cache_dir: str | Path, workers: int | None = None,
               progress: bool = True) -> list[Recording]:
    """Every recording of ``cfg``, memory-mapped from its store (generated where missing or damaged)."""
    store = _store(cfg, Path(cache_dir))
    names = [_entry_name(i) for i in range(cfg.n_subjects * len(cfg.classes) * cfg.trials)]
    entries = store.fill(names, _producer(cfg, workers, progress))
    recs = []
    for name in names:
        ((a, arr),) = store.arrays(entries[name])
        recs.append(Recording(label=a["label"], subject=a["subject"], trial=a["trial"], duration_us=a["duration_us"],
                              events=arr["events"], event_size=tuple(a["event_size"]), depth=arr["depth"],
                              depth_t_us=arr["depth_t_us"], fps=a["fps"]))
    return recs


def generate(cfg: SyntheticConfig, cache_dir: str | Path, workers: int | None = None, progress=True) -> Path:
    """Generate (or reuse, after checking it) the store for ``cfg`` and return its path."""
    recordings(cfg, cache_dir, workers, progress)
    return _store(cfg, Path(cache_dir)).path


def load(path: str | Path) -> tuple[list[Recording], list[str]]:
    """All recordings of a generated store, and the class names."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            fields = json.loads(f.attrs["identity"])["synthetic"]
    except (OSError, KeyError, ValueError) as exc:
        raise RuntimeError(f"cannot read synthetic dataset {path}: {exc}; delete it to regenerate") from exc
    cfg = SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
    return recordings(cfg, path.parent, workers=1, progress=False), list(cfg.classes)
