"""Real data sources: a ``data`` config -> a cross-subject :class:`Split` of Recordings.

Every source keeps its own split protocol (DVS-Gesture's official user split, UTD's
cross-subject split, the bags' configured test subjects). Unreadable files are skipped and
reported (``on_error: skip``, listed in ``Split.skipped``) or raise (``on_error: fail``).
Decoded, windowed samples are cached in HDF5, keyed by the source files (path, size, mtime)
and the preprocessing keys of the config, so a trial that only changes the network never
decodes a file again.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .readers import dvs_gesture, utd
from .readers.aedat import read_aedat
from .readers.errors import DataFormatError
from .readers.rosbag import read_bag
from .types import EVENT_DTYPE, Recording

log = logging.getLogger(__name__)

CACHE_VERSION = 2


def _conf_dir() -> Path:
    """The packaged Hydra config root (conf/ in a checkout, snnstudy/conf when installed)."""
    import snnstudy.conf

    return Path(snnstudy.conf.__file__).resolve().parent


CONF_DIR = _conf_dir()
VOCAB_DIR = CONF_DIR / "_vocabulary"
# Keys that change what is decoded; anything else (e.g. on_error) does not touch the cache.
PREPROCESS_KEYS = ("window_ms", "crop", "resize", "sensor_size", "fps", "event_topic", "depth_topic", "honour_valid",
                   "labels", "bag_labels", "subject_pattern", "classes", "actions", "variable", "modalities")


@dataclass
class Sample:
    """One labelled sample before decoding: where it comes from and how to cut it."""

    path: Path
    label: str  # native class name
    subject: int
    trial: int
    split: str  # "train" | "test"
    start_us: int | None = None
    end_us: int | None = None
    row: int = 0  # 1-based data row in the labels CSV (0: whole file)
    class_id: int = 0  # 1-based class number as the labels CSV has it


# ------------------------------------------------------------------------------------------
# Vocabulary
# ------------------------------------------------------------------------------------------


def _yaml(path: Path) -> dict:
    import copy

    # keyed by the file's mtime and the SNNSTUDY_* variables its ${oc.env:...} roots read
    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith("SNNSTUDY_")))
    return copy.deepcopy(_yaml_cached(path, _mtime(path), env))


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


@functools.lru_cache(maxsize=64)
def _yaml_cached(path: Path, mtime: int | None, env: tuple) -> dict:
    from omegaconf import OmegaConf

    if mtime is None:
        raise FileNotFoundError(f"config file {path} not found")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def vocabulary(set_name: str) -> list[str]:
    """The gesture names of a shared vocabulary set ('core' or 'extended'), in label order."""
    sets = _yaml(VOCAB_DIR / "sets.yaml")
    if set_name not in sets:
        raise ValueError(f"data.vocabulary={set_name!r}: choose one of {sorted(sets)} ({VOCAB_DIR / 'sets.yaml'})")
    return list(sets[set_name])


def vocab_mapping(dataset: str) -> dict[str, str]:
    """Native class name -> shared gesture name for one dataset (unmapped classes are absent)."""
    m = _yaml(VOCAB_DIR / f"{dataset}.yaml")
    return {str(native): str(shared) for shared, native in m.items() if native is not None}


# ------------------------------------------------------------------------------------------
# Indexing (file names and label files only; nothing is decoded)
# ------------------------------------------------------------------------------------------


def _require_root(cfg: Mapping) -> Path:
    root = cfg.get("root")
    if root in (None, "", "???", "null"):
        raise ValueError(f"data.root must point at the {cfg.get('name')} release you downloaded (or set its SNNSTUDY_*_ROOT variable)")
    root = Path(str(root)).expanduser()
    if not root.exists():
        raise FileNotFoundError(f"data.root={root} does not exist")
    return root


def index_dvs_gesture(cfg: Mapping, skipped: list[str]) -> tuple[list[Sample], list[str]]:
    root = _require_root(cfg)
    trials = dvs_gesture.find_trials(root)
    if not trials:
        raise FileNotFoundError(f"{root}: no userNN_<light>.aedat files found")
    split = dvs_gesture.official_split(root, trials)
    which = {tr.path: name for name, trs in split.items() for tr in trs}
    classes = list(cfg.get("classes") or dvs_gesture.CLASSES)
    samples = []
    lights = sorted({tr.light for tr in trials})
    for tr in trials:
        if tr.path not in which:
            continue
        try:
            if not tr.labels.exists():
                raise DataFormatError(tr.path, f"labels file {tr.labels.name} is missing")
            rows = dvs_gesture.read_labels(tr.labels, len(classes))
        except DataFormatError as exc:
            _skip(cfg, skipped, exc)
            continue
        for k, (c, s, e) in enumerate(rows, start=1):
            samples.append(Sample(tr.path, classes[c - 1], tr.user, lights.index(tr.light), which[tr.path],
                                  int(s), int(e), k, int(c)))
    return samples, classes


def index_utd(cfg: Mapping, skipped: list[str]) -> tuple[list[Sample], list[str]]:
    root = _require_root(cfg)
    actions = list(cfg.get("actions") or [])
    if not actions:
        raise ValueError("data.actions: the action names of the release (1-based order) are required")
    test = {int(s) for s in cfg.get("test_subjects") or []}
    suffix = "_depth_K2.mat" if cfg.get("variable") == "depth_K2" else "_depth.mat"
    samples = []
    for p in sorted(root.rglob(f"*{suffix}")):
        try:
            a, s, t = utd.parse_name(p)
            if not 1 <= a <= len(actions):
                raise DataFormatError(p, f"action a{a} outside 1..{len(actions)} (data.actions)")
        except DataFormatError as exc:
            _skip(cfg, skipped, exc)
            continue
        samples.append(Sample(p, actions[a - 1], s, t, "test" if s in test else "train"))
    if not samples:
        raise FileNotFoundError(f"{root}: no aA_sS_tT{suffix} files found")
    return samples, actions


def _bag_paths(root: Path) -> list[Path]:
    if root.is_file() or (root / "metadata.yaml").exists():
        return [root]
    found = sorted(set(root.rglob("*.bag")) | {p.parent for p in root.rglob("metadata.yaml")})
    lone = [p for p in root.rglob("*.db3") if not (p.parent / "metadata.yaml").exists()]
    lone += [p for p in root.rglob("*.mcap") if not (p.parent / "metadata.yaml").exists()]
    return sorted(found + lone)


def _bag_labels_csv(bag: Path) -> Path:
    stem = bag.name if bag.is_dir() else bag.stem
    return bag.parent / f"{stem}_labels.csv"


def index_rosbag(cfg: Mapping, skipped: list[str]) -> tuple[list[Sample], list[str]]:
    root = _require_root(cfg)
    classes = list(cfg.get("classes") or [])
    if not classes:
        raise ValueError("data.classes: the gesture names the bags' labels refer to are required")
    pattern = re.compile(cfg.get("subject_pattern") or r"(?:user|subject|s)(\d+)")
    test = {int(s) for s in cfg.get("test_subjects") or []}
    mode = cfg.get("labels", "csv")
    per_bag = dict(cfg.get("bag_labels") or {})
    bags = _bag_paths(root)
    if not bags:
        raise FileNotFoundError(f"{root}: no ROS bags (.bag, rosbag2 folders, .db3, .mcap) found")
    samples = []
    for k, bag in enumerate(bags):
        stem = bag.name if bag.is_dir() else bag.stem
        m = pattern.search(stem)
        subject = int(m[1]) if m else 0
        split = "test" if subject in test else "train"
        try:
            if mode == "csv":
                csv = _bag_labels_csv(bag)
                if not csv.exists():
                    raise DataFormatError(bag, f"labels file {csv.name} is missing (data.labels=csv)")
                rows = dvs_gesture.read_labels(csv, len(classes))
                samples += [Sample(bag, classes[c - 1], subject, k, split, int(s), int(e), r, int(c))
                            for r, (c, s, e) in enumerate(rows, start=1)]
            elif mode == "per_bag":
                name = per_bag.get(stem) or bag.parent.name
                if name not in classes:
                    raise DataFormatError(bag, f"no label: {stem!r} not in data.bag_labels and folder "
                                               f"{bag.parent.name!r} is not a class")
                samples.append(Sample(bag, name, subject, k, split))
            else:
                raise ValueError(f"data.labels={mode!r}: choose csv or per_bag")
        except DataFormatError as exc:
            _skip(cfg, skipped, exc)
    return samples, classes


INDEXERS: dict[str, Callable] = {
    "dvs_gesture": index_dvs_gesture,
    "utd_mhad": index_utd,
    "utd_kinect2": index_utd,
    "rosbag": index_rosbag,
}
MODALITIES = {"dvs_gesture": ("event",), "utd_mhad": ("depth",), "utd_kinect2": ("depth",),
              "rosbag": ("event", "depth")}


def _skip(cfg: Mapping, skipped: list[str], exc: Exception):
    if cfg.get("on_error", "skip") == "fail":
        raise exc
    log.warning("skipping: %s", exc)
    skipped.append(str(exc))


def index(cfg: Mapping) -> dict:
    """Counts for ``python -m snnstudy.data index``: samples, classes, subjects, split sizes."""
    skipped: list[str] = []
    if cfg.get("name") not in INDEXERS:
        raise ValueError(f"index reads one release: --dataset {cfg.get('name')!r} is not one of {sorted(INDEXERS)} "
                         f"(index each source of a combined dataset on its own)")
    cfg = with_defaults(cfg)
    samples, classes = INDEXERS[cfg["name"]](cfg, skipped)
    return {
        "dataset": cfg["name"],
        "samples": len(samples),
        "classes": classes,
        "subjects": sorted({s.subject for s in samples}),
        "splits": {k: sum(s.split == k for s in samples) for k in ("train", "test")},
        "per_class": {c: sum(s.label == c for s in samples) for c in classes},
        "skipped": skipped,
    }


# ------------------------------------------------------------------------------------------
# Decoding
# ------------------------------------------------------------------------------------------


def _crop_events(ev: np.ndarray, size, crop):
    if not crop:
        return ev, size
    x0, y0, w, h = (int(v) for v in crop)
    keep = (ev["x"] >= x0) & (ev["x"] < x0 + w) & (ev["y"] >= y0) & (ev["y"] < y0 + h)
    ev = ev[keep].copy()
    ev["x"] -= x0
    ev["y"] -= y0
    return ev, (w, h)


def _crop_depth(depth: np.ndarray, crop):
    if not crop:
        return depth
    x0, y0, w, h = (int(v) for v in crop)
    return np.ascontiguousarray(depth[:, y0 : y0 + h, x0 : x0 + w])


def _resize_for(cfg: Mapping, modality: str):
    """``data.resize``: [width, height] for every modality, or {event: [w, h], depth: [w, h]}."""
    r = cfg.get("resize")
    if isinstance(r, Mapping):
        r = r.get(modality)
    if r is not None and (len(r) != 2 or min(int(v) for v in r) < 1):
        raise ValueError(f"data.resize={cfg.get('resize')!r}: give [width, height] or {{event: [w, h], depth: [w, h]}}")
    return r


def _resize_events(ev: np.ndarray, size, resize):
    """Scale coordinates to ``resize`` (width, height) as the encoder does (``x * W' // W``)."""
    if not resize or ev is None or size is None:
        return ev, size
    w, h = (int(v) for v in resize)
    if (w, h) == tuple(size):
        return ev, size
    ev = ev.copy()
    ev["x"] = ev["x"].astype(np.int64) * w // int(size[0])
    ev["y"] = ev["y"].astype(np.int64) * h // int(size[1])
    return ev, (w, h)


def _resize_depth(depth: np.ndarray | None, resize):
    """Area-resize depth to ``resize`` (width, height), averaging valid pixels only (the
    encoder's rule), back to uint16 millimetres."""
    if not resize or depth is None or depth.shape[1:] == (int(resize[1]), int(resize[0])):
        return depth
    from snnstudy.encoding import downsample_depth

    if len(depth) == 0:
        return np.zeros((0, int(resize[1]), int(resize[0])), np.uint16)
    return np.rint(downsample_depth(depth, (int(resize[0]), int(resize[1])))).astype(np.uint16)


def _window(ev, depth, depth_t, window_ms):
    if not window_ms:
        return ev, depth, depth_t
    w = int(float(window_ms) * 1000)
    if ev is not None:
        ev = ev[ev["t"] < w]
    if depth is not None:
        keep = depth_t < w
        depth, depth_t = depth[keep], depth_t[keep]
    return ev, depth, depth_t


def _decode_file(cfg: Mapping, path: Path, samples: list[Sample]) -> list[tuple[Sample, Recording]]:
    """All samples of one file (a file is decoded once however many label rows it has)."""
    name = cfg["name"]
    window_ms, crop = cfg.get("window_ms"), cfg.get("crop")
    out = []
    if name == "dvs_gesture":
        size = tuple(cfg.get("sensor_size") or dvs_gesture.SENSOR_SIZE)
        ev, info = read_aedat(path, sensor_size=size, honour_valid=bool(cfg.get("honour_valid", False)))
        rows = np.array([(s.class_id, s.start_us, s.end_us) for s in samples], np.int64)
        segs = dvs_gesture.slice_rows(ev, rows, path, row_numbers=[s.row for s in samples])
        for smp, (_, seg, s, e) in zip(samples, segs, strict=True):
            seg, csize = _crop_events(seg, size, crop)
            seg, csize = _resize_events(seg, csize, _resize_for(cfg, "event"))
            seg, _, _ = _window(seg, None, None, window_ms)
            dur = e - s if not window_ms else min(e - s, int(float(window_ms) * 1000))
            out.append((smp, Recording(0, smp.subject, smp.trial, dur, events=seg, event_size=csize)))
    elif name in ("utd_mhad", "utd_kinect2"):
        depth = _crop_depth(utd.read_depth_mat(path, cfg.get("variable")), crop)
        depth = _resize_depth(depth, _resize_for(cfg, "depth"))
        fps = float(cfg.get("fps", 30))
        t = np.round(np.arange(len(depth)) * 1e6 / fps).astype(np.int64)
        _, depth, t = _window(None, depth, t, window_ms)
        rec = Recording(0, samples[0].subject, samples[0].trial, int(round(len(depth) * 1e6 / fps)),
                        depth=depth, depth_t_us=t, fps=fps)
        out.append((samples[0], rec))
    elif name == "rosbag":
        need = tuple(cfg.get("modalities") or ("event", "depth"))
        bag = read_bag(path, cfg.get("event_topic"), cfg.get("depth_topic"), need=need)
        fps = cfg.get("fps")
        if bag.depth_t_us is not None and len(bag.depth_t_us) > 1 and not fps:
            fps = float(1e6 / np.median(np.diff(bag.depth_t_us)))
        span = (0, bag.duration_us - 1)
        for smp in samples:
            s, e = (smp.start_us, smp.end_us) if smp.start_us is not None else (0, bag.duration_us)
            if e <= span[0] or s > span[1]:
                raise DataFormatError(path, f"label row {smp.row} ({smp.class_id},{s},{e}) lies outside "
                                            f"the recording [0, {span[1]}] us")
            ev = depth = dt = None
            size = None
            # both streams are decoded (the clock's origin is the earlier of them), only the
            # configured modalities are kept
            if bag.events is not None and "event" in need:
                t = bag.events["t"]
                i, j = np.searchsorted(t, [s, e])
                ev = bag.events[i:j].copy()
                ev["t"] -= s
                ev, size = _crop_events(ev, (bag.width, bag.height), crop)
                ev, size = _resize_events(ev, size, _resize_for(cfg, "event"))
            if bag.depth is not None and "depth" in need:
                keep = (bag.depth_t_us >= s) & (bag.depth_t_us < e)
                depth = _resize_depth(_crop_depth(bag.depth[keep], crop), _resize_for(cfg, "depth"))
                dt = bag.depth_t_us[keep] - s
            ev, depth, dt = _window(ev, depth, dt, window_ms)
            dur = e - s if not window_ms else min(e - s, int(float(window_ms) * 1000))
            out.append((smp, Recording(0, smp.subject, smp.trial, dur, events=ev, event_size=size,
                                       depth=depth, depth_t_us=dt, fps=fps)))
    else:
        raise ValueError(f"data.name={name!r} has no decoder")
    return out


# ------------------------------------------------------------------------------------------
# Cache
# ------------------------------------------------------------------------------------------


def cache_key(cfg: Mapping, files: list[Path], samples: list[Sample] = ()) -> str:
    """Hash of the preprocessing config, each source file's path, size and mtime, and the
    labelled intervals (so an edited labels CSV is decoded again)."""
    stats = []
    for p in files:
        if p.is_dir():  # a rosbag2 folder: its files
            parts = sorted(q for q in p.rglob("*") if q.is_file())
            stats.append([str(p), [[q.name, q.stat().st_size, q.stat().st_mtime_ns] for q in parts]])
        elif p.exists():
            st = p.stat()
            stats.append([str(p), st.st_size, st.st_mtime_ns])
        else:
            stats.append([str(p), None])
    pre = {k: cfg.get(k) for k in PREPROCESS_KEYS if k in cfg}
    rows = [[str(s.path), s.label, s.subject, s.trial, s.split, s.start_us, s.end_us] for s in samples]
    blob = json.dumps([CACHE_VERSION, cfg["name"], pre, stats, rows], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _save(path: Path, pairs: list[tuple[Sample, Recording]], skipped: list[str]):
    """One HDF5 file per source: every sample's events in one contiguous dataset (and depth in
    another when all frames share a shape), so a later load memory-maps them instead of reading."""
    import h5py

    tmp = path.with_suffix(".tmp")
    evs = [rec.events for _, rec in pairs if rec.events is not None]
    deps = [rec.depth for _, rec in pairs if rec.depth is not None]
    with h5py.File(tmp, "w") as f:
        f.attrs["version"] = CACHE_VERSION
        f.attrs["skipped"] = json.dumps(skipped)
        ev_index, dp_index, meta = [0], [0], []
        for smp, rec in pairs:
            if rec.events is not None:
                ev_index.append(ev_index[-1] + len(rec.events))
            if rec.depth is not None:
                dp_index.append(dp_index[-1] + len(rec.depth))
            meta.append([str(smp.path), smp.label, int(smp.subject), int(smp.trial), smp.split,
                         int(rec.duration_us), [int(v) for v in rec.event_size] if rec.event_size else None,
                         float(rec.fps) if rec.fps else None, rec.events is not None, rec.depth is not None])
        f.attrs["meta"] = json.dumps(meta)
        # contiguous (no chunks, no filters): memory-mappable at the dataset's file offset
        f.create_dataset("events", data=np.concatenate(evs) if evs else np.zeros(0, EVENT_DTYPE))
        f.create_dataset("event_index", data=np.array(ev_index, np.int64))
        if deps:
            if len({d.shape[1:] for d in deps}) == 1:
                f.create_dataset("depth", data=np.concatenate(deps))
            else:  # frames of different sizes within one source: one dataset per sample
                g = f.create_group("depth_parts")
                for i, d in enumerate(deps):
                    g.create_dataset(str(i), data=d)
            f.create_dataset("depth_t_us", data=np.concatenate(
                [rec.depth_t_us for _, rec in pairs if rec.depth is not None]).astype(np.int64))
        f.create_dataset("depth_index", data=np.array(dp_index, np.int64))
    tmp.replace(path)


def _mapped(path: Path, ds) -> np.ndarray:
    """A copy-on-write memory map of a contiguous HDF5 dataset (read into memory otherwise)."""
    offset = ds.id.get_offset()
    if offset is None or ds.size == 0 or ds.chunks is not None or ds.compression is not None:
        return ds[()]
    return np.memmap(path, dtype=ds.dtype, mode="c", offset=offset, shape=ds.shape)


def _load(path: Path) -> tuple[list[tuple[Sample, Recording]], list[str]]:
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        if int(f.attrs.get("version", 0)) != CACHE_VERSION:
            raise ValueError(f"cache version {f.attrs.get('version')} != {CACHE_VERSION}")
        meta = json.loads(f.attrs["meta"])
        skipped = json.loads(f.attrs["skipped"])
        events, ev_index = _mapped(path, f["events"]), f["event_index"][()]
        dp_index = f["depth_index"][()]
        depth = _mapped(path, f["depth"]) if "depth" in f else None
        parts = f.get("depth_parts")
        depth_t = f["depth_t_us"][()] if "depth_t_us" in f else None
        ei = di = 0
        paths: dict[str, Path] = {}
        for p, label, subj, trial, split, dur, size, fps, has_ev, has_dp in meta:
            ev = dt = dp = None
            if has_ev:
                ev = events[ev_index[ei] : ev_index[ei + 1]]
                ei += 1
            if has_dp:
                a, b = dp_index[di], dp_index[di + 1]
                dp = depth[a:b] if depth is not None else parts[str(di)][()]
                dt = depth_t[a:b]
                di += 1
            rec = Recording(0, subj, trial, dur, events=ev, event_size=tuple(size) if size else None,
                            depth=dp, depth_t_us=dt, fps=fps)
            path = paths.get(p) or paths.setdefault(p, Path(p))
            out.append((Sample(path, label, subj, trial, split), rec))
    return out, skipped


# ------------------------------------------------------------------------------------------
# Split
# ------------------------------------------------------------------------------------------


def decode_source(cfg: Mapping, cache_dir: Path | None, progress: bool = False):
    """(sample, recording) pairs of one source, the skipped files, and its native classes."""
    skipped: list[str] = []
    samples, classes = INDEXERS[cfg["name"]](cfg, skipped)
    by_file: dict[Path, list[Sample]] = {}
    for s in samples:
        by_file.setdefault(s.path, []).append(s)
    cache = None
    if cache_dir is not None and cfg.get("cache", True):
        cache = Path(cache_dir) / "decoded" / f"{cfg['name']}-{cache_key(cfg, sorted(by_file), samples)}.h5"
        if cache.exists():
            try:
                pairs, cached_skips = _load(cache)
                return pairs, skipped + cached_skips, classes
            except (OSError, KeyError, ValueError) as exc:
                log.warning("cache %s unreadable (%s); decoding again", cache, exc)
    pairs, decode_skips = [], []
    items = list(by_file.items())
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc=f"decoding {cfg['name']}", unit="file")
    for path, smps in items:
        try:
            pairs += _decode_file(cfg, path, smps)
        except (DataFormatError, OSError) as exc:
            err = exc if isinstance(exc, DataFormatError) else DataFormatError(path, str(exc))
            _skip(cfg, decode_skips, err)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        _save(cache, pairs, decode_skips)
    return pairs, skipped + decode_skips, classes


def load_split(cfg: Mapping, cache_dir: Path | None, progress: bool = False):
    """A Split of one real source, or of several (``name: multi``) on a shared vocabulary."""
    from . import Split

    if cfg["name"] == "multi":
        return _load_multi(cfg, cache_dir, progress)
    cfg = with_defaults(cfg)
    pairs, skipped, classes = decode_source(cfg, cache_dir, progress)
    names, to_shared = classes, None
    if cfg.get("vocabulary"):
        names = vocabulary(cfg["vocabulary"])
        to_shared = vocab_mapping(cfg.get("vocabulary_file", cfg["name"]))
    train, test = [], []
    for smp, rec in pairs:
        label = to_shared.get(smp.label) if to_shared is not None else smp.label
        if label not in names:
            continue
        rec.label = names.index(label)
        (test if smp.split == "test" else train).append(rec)
    # one canonical order (subject, class, trial), the embedded dataset's, whatever the file order
    train.sort(key=_order)
    test.sort(key=_order)
    return Split(train=train, test=test, classes=list(names), modalities=_modalities(cfg, train + test),
                 skipped=skipped)


def _order(rec: Recording) -> tuple[int, int, int]:
    return rec.subject, rec.label, rec.trial


def _modalities(cfg, recs) -> tuple[str, ...]:
    mods = MODALITIES.get(cfg["name"], ("event", "depth"))
    if cfg["name"] == "rosbag":
        mods = tuple(m for m in mods if all((r.events if m == "event" else r.depth) is not None for r in recs))
    return mods


def with_defaults(cfg: Mapping) -> dict:
    """``cfg`` over conf/data/<name>.yaml, so a partial source config (e.g. only name and root,
    as in data=paper's per-arm entries) gets the classes, split and topics of its dataset."""
    return {**source_defaults(cfg.get("name")), **cfg}


def source_defaults(name: str | None) -> dict:
    """conf/data/<name>.yaml, the base every multi-source entry is merged over."""
    if name not in INDEXERS:
        raise ValueError(f"data.sources: unknown source {name!r}; choose from {sorted(INDEXERS)}")
    return _yaml(CONF_DIR / "data" / f"{name}.yaml")


def _load_multi(cfg: Mapping, cache_dir, progress):
    from . import Split

    if not cfg.get("vocabulary"):
        raise ValueError("data.vocabulary (core | extended) is required to combine sources")
    subs = cfg.get("sources") or []
    if not subs:
        raise ValueError("data.sources: list the sources to combine")
    parts = []
    for sub in subs:
        sub = {**source_defaults(sub.get("name")), "on_error": cfg.get("on_error", "skip"), **sub,
               "vocabulary": cfg["vocabulary"]}
        parts.append(load_split(sub, cache_dir, progress))
    mods = tuple(m for m in ("event", "depth") if all(m in p.modalities for p in parts))
    if not mods:
        raise ValueError(f"data.sources share no modality: {[p.modalities for p in parts]}")
    return Split(
        train=[r for p in parts for r in p.train],
        test=[r for p in parts for r in p.test],
        classes=parts[0].classes,
        modalities=mods,
        skipped=[s for p in parts for s in p.skipped],
    )
