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

The generator lives in two modules: :mod:`.synthetic_body` (the body and its gestures) and
:mod:`.synthetic_render` (the cameras, the sensors, one recording per call); this one holds the
config and assembles the dataset. Their names are re-exported here, where the tests and the
command line look for them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing as mp
import os
import signal
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .store import STORE_VERSION, SampleStore
from .synthetic_body import GESTURES, _sample_subject
from .synthetic_body import Subject as Subject
from .synthetic_body import _body_capsules as _body_capsules
from .synthetic_body import _hand_paths as _hand_paths
from .synthetic_body import _ik as _ik
from .synthetic_body import _keyframes as _keyframes
from .synthetic_body import _smooth_noise as _smooth_noise
from .synthetic_body import _smoothstep as _smoothstep
from .synthetic_render import _LIGHT as _LIGHT
from .synthetic_render import _Camera as _Camera
from .synthetic_render import _depth_sensor as _depth_sensor
from .synthetic_render import _generate_one
from .synthetic_render import _render as _render
from .synthetic_render import _simulate_events as _simulate_events
from .synthetic_render import _wall_texture as _wall_texture
from .types import EVENT_DTYPE as EVENT_DTYPE
from .types import Recording

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1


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


def _ignore_interrupt() -> None:
    """A pool worker leaves Ctrl-C to the main process, which ends the pool (a worker's own
    KeyboardInterrupt would print its traceback beside the main one's)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
                with mp.get_context("spawn").Pool(n_workers, initializer=_ignore_interrupt) as pool:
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
