"""The synthetic body and its gestures (part of :mod:`.synthetic`, the embedded dataset).

An articulated 3-D body (capsules for torso, head, legs and two two-segment arms, spheres for
the hands) whose hands follow one gesture's path, arms by two-bone inverse kinematics. Body
frame: metres, x to the camera's right (the subject's LEFT, since the subject faces the
camera), y up, z away from the camera; origin at the pelvis.

Everything here is a pure function of its arguments and random generator: a change to what it
returns changes the generated data, so it must come with a new ``synthetic.GENERATOR_VERSION``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
