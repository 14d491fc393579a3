"""The data CLI: inspect a file, index a release, export the synthetic dataset, benchmark decoders.

    python -m snnstudy.data inspect PATH [--event-topic T] [--depth-topic T]
        PATH: AEDAT 2.0 / 3.1 / 4.0, Prophesee RAW (EVT 2.0 / 3.0), UTD .mat, labels CSV, a ROS1
        .bag, a ROS2 bag folder (also with an empty storage_identifier) or a bare .mcap / .db3
    python -m snnstudy.data index ROOT --dataset NAME [--set key=value ...]
    python -m snnstudy.data export --format dvs_gesture|utd_mhad|rosbag1|rosbag2 OUT [--set key=value ...]
    python -m snnstudy.data bench [--events N] [--bag BAG] [--files N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import snnstudy._shadow  # noqa: F401  (a folder named snnstudy hiding the package: one line)

from .readers import EVENT_FORMATS, DataFormatError, read_event_file, sniff

LIGHTS = ("fluorescent", "fluorescent_led", "lab", "led", "natural")


def _event_stats(ev: np.ndarray, width: int, height: int, triggers: int = 0) -> dict:
    return {
        "events": int(len(ev)),
        "on": int(np.count_nonzero(ev["p"])),
        "off": int(len(ev) - np.count_nonzero(ev["p"])),
        "triggers": int(triggers),
        "t_first_us": int(ev["t"][0]) if len(ev) else None,
        "t_last_us": int(ev["t"][-1]) if len(ev) else None,
        "width": int(width),
        "height": int(height),
    }


def _depth_stats(depth: np.ndarray) -> dict:
    return {
        "frames": int(depth.shape[0]),
        "shape": list(depth.shape),
        "dtype": str(depth.dtype),
        "min": int(depth.min()) if depth.size else None,
        "max": int(depth.max()) if depth.size else None,
    }


def inspect(path: str | Path, event_topic: str | None = None, depth_topic: str | None = None,
            sensor_size: tuple[int, int] | None = None) -> dict:
    """One JSON-able summary of an event, depth or bag file."""
    path = Path(path)
    fmt = sniff(path)
    out: dict = {"path": str(path), "format": fmt}
    if fmt in EVENT_FORMATS:
        ev, meta = read_event_file(path, sensor_size)
        info = meta.info
        out.update(_event_stats(ev, meta.width, meta.height, len(meta.triggers)))
        out["size_from"] = getattr(info, "size_from", "file header")
        if fmt.startswith("aedat"):
            out.update(packets=info.packets, skipped_packets={str(k): v for k, v in info.skipped_packets.items()})
        if fmt == "aedat4.0":
            kinds = np.unique(meta.triggers["type"], return_counts=True)
            out.update(camera=info.camera, compression=info.compression, event_stream=info.event_stream,
                       streams={s.name: s.type for s in info.streams}, frames=info.frame_count,
                       triggers_by_type={str(int(k)): int(c) for k, c in zip(*kinds, strict=True)})
        elif fmt.startswith("raw_"):
            out.update(encoding=info.encoding, geometry_from=info.geometry_from, words=info.words,
                       triggers_by_value={str(v): int(np.count_nonzero(meta.triggers["p"] == v)) for v in (0, 1)})
        out["truncated"] = meta.truncated
    elif fmt.startswith("mat_"):
        from .readers.utd import read_depth_mat

        depth = read_depth_mat(path)
        out.update(_depth_stats(depth))
        out["stored_shape"] = [depth.shape[1], depth.shape[2], depth.shape[0]]  # MATLAB (H, W, F)
    elif fmt.startswith("rosbag"):
        from .readers.rosbag import read_bag

        bag = read_bag(path, event_topic, depth_topic)
        out["topics"] = bag.topics
        out["event_topic"], out["depth_topic"] = bag.event_topic, bag.depth_topic
        if bag.events is not None:
            out.update(_event_stats(bag.events, bag.width, bag.height, len(bag.triggers)))
            out["triggers_by_value"] = {str(v): int(np.count_nonzero(bag.triggers["p"] == v)) for v in (0, 1)}
        if bag.depth is not None:
            out.update(_depth_stats(bag.depth))
        out["duration_us"] = bag.duration_us
    elif fmt == "labels_csv":
        from .readers.dvs_gesture import read_labels

        rows = read_labels(path, None)
        out.update(rows=len(rows), classes=sorted({int(c) for c in rows[:, 0]}))
    return out


def _data_cfg(name: str, root: str | None, sets: list[str]) -> dict:
    from omegaconf import OmegaConf

    from .sources import CONF_DIR

    f = CONF_DIR / "data" / f"{name}.yaml"
    if not f.exists():
        raise SystemExit(f"unknown dataset {name!r}: no {f}")
    cfg = OmegaConf.load(f)
    if root is not None:
        cfg.root = root
    cfg.merge_with_dotlist(list(sets))
    return OmegaConf.to_container(cfg, resolve=True)


def export(fmt: str, out: Path, sets: list[str], cache_dir: Path, progress: bool = False,
           debug: str | None = None) -> dict:
    """Write the synthetic dataset in a real layout; returns what was written and the data
    overrides that train on it through the real readers.

    ``debug`` names a conf/debug preset (``smoke``) whose ``data`` keys are applied first, so
    the export is the very dataset that ``python -m snnstudy +debug=smoke`` trains on.
    """
    import dataclasses

    from omegaconf import OmegaConf

    from . import synthetic
    from .sources import CONF_DIR

    base = OmegaConf.load(CONF_DIR / "data" / "synthetic.yaml")
    if debug:
        preset = CONF_DIR / "debug" / f"{debug}.yaml"
        if not preset.exists():
            raise ValueError(f"export --debug {debug}: no {preset}")
        base = OmegaConf.merge(base, OmegaConf.load(preset).get("data") or {})
    base.merge_with_dotlist(list(sets))
    cfg = OmegaConf.to_container(base, resolve=True)
    fields = {f.name for f in dataclasses.fields(synthetic.SyntheticConfig)}
    sc = synthetic.SyntheticConfig(
        **{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items() if k in fields}
    )
    path = synthetic.generate(sc, cache_dir, workers=cfg.get("workers"), progress=progress)
    recs, classes = synthetic.load(path)
    test_subjects = sorted(int(s) + 1 for s in cfg.get("test_subjects", []))
    val_subjects = sorted(int(s) + 1 for s in cfg.get("val_subjects", []))
    return export_recordings(fmt, out, recs, classes, test_subjects, val_subjects=val_subjects)


def export_recordings(fmt: str, out: Path, recs, classes: list[str], test_subjects: list[int], val_subjects=(),
                      gap_us: int = 200_000) -> dict:
    """Recordings (0-based subject/trial) in a real layout; subjects are written 1-based."""
    from . import writers

    out.mkdir(parents=True, exist_ok=True)
    files = []
    overrides = [f"data.classes=[{','.join(classes)}]", f"data.test_subjects=[{','.join(map(str, test_subjects))}]",
                 f"data.val_subjects=[{','.join(map(str, val_subjects))}]"]
    if fmt == "utd_mhad":
        for r in recs:
            p = out / f"a{r.label + 1}_s{r.subject + 1}_t{r.trial + 1}_depth.mat"
            files.append(str(writers.write_utd_mat(p, r.depth)))
        overrides = ["data=utd_mhad", f"data.root={out}", f"data.actions=[{','.join(classes)}]",
                     *overrides[1:], f"data.fps={recs[0].fps:g}"]
        return {"format": fmt, "files": len(files), "overrides": overrides}
    groups: dict[tuple[int, int], list] = {}
    for r in recs:
        groups.setdefault((r.subject, r.trial), []).append(r)
    if fmt == "dvs_gesture":
        if max(t for _, t in groups) >= len(LIGHTS):
            raise SystemExit(f"export dvs_gesture: at most {len(LIGHTS)} trials per subject (one per lighting)")
        root = out / "DvsGesture"
        root.mkdir(exist_ok=True)
        train, test = [], []
        for (s, t), rs in sorted(groups.items()):
            ev, rows, _, _ = _concat(rs, gap_us)
            name = f"user{s + 1:02d}_{LIGHTS[t]}"
            writers.write_aedat31(root / f"{name}.aedat", ev)
            writers.write_labels_csv(root / f"{name}_labels.csv", rows)
            (test if s + 1 in test_subjects else train).append(f"{name}.aedat")
            files.append(name)
        (root / "trials_to_train.txt").write_text("".join(f + "\n" for f in train))
        (root / "trials_to_test.txt").write_text("".join(f + "\n" for f in test))
        w, h = recs[0].event_size
        overrides = ["data=dvs_gesture", f"data.root={root}", overrides[0], overrides[2], f"data.sensor_size=[{w},{h}]"]
        return {"format": fmt, "files": len(files), "overrides": overrides}
    if fmt in ("rosbag1", "rosbag2"):
        for (s, t), rs in sorted(groups.items()):
            ev, rows, depth, depth_t = _concat(rs, gap_us)
            t_first = min(int(ev["t"][0]) if len(ev) else 1 << 62, int(depth_t[0]))
            ev["t"] -= t_first
            depth_t = depth_t - t_first
            rows = [(c, a - t_first, b - t_first) for c, a, b in rows]
            stem = f"s{s + 1}_t{t + 1}"
            bag = out / (f"{stem}.bag" if fmt == "rosbag1" else stem)
            if bag.exists():
                raise SystemExit(f"export: {bag} exists; choose an empty OUT")
            writers.write_rosbag(bag, 1 if fmt == "rosbag1" else 2, ev, rs[0].event_size, depth, depth_t)
            writers.write_labels_csv(out / f"{stem}_labels.csv", rows)
            files.append(str(bag))
        overrides = ["data=rosbag", f"data.root={out}", *overrides, f"data.fps={recs[0].fps:g}"]
        return {"format": fmt, "files": len(files), "overrides": overrides}
    raise SystemExit(f"export: unknown --format {fmt!r} (dvs_gesture, utd_mhad, rosbag1, rosbag2)")


def _quote(override: str) -> str:
    return f"'{override}'" if any(c in override for c in "[],= ") and "=[" in override else override


def _concat(recs, gap_us):
    """One continuous recording of several samples, gap_us apart, with their label rows."""
    from .types import EVENT_DTYPE

    evs, rows, depths, dts = [], [], [], []
    off = 0
    for r in sorted(recs, key=lambda r: r.label):
        if r.events is not None:
            e = r.events.copy()
            e["t"] += off
            evs.append(e)
        if r.depth is not None:
            depths.append(r.depth)
            dts.append(r.depth_t_us.astype(np.int64) + off)
        rows.append((r.label + 1, off, off + r.duration_us))
        off += r.duration_us + gap_us
    ev = np.concatenate(evs) if evs else np.zeros(0, EVENT_DTYPE)
    depth = np.concatenate(depths) if depths else None
    depth_t = np.concatenate(dts) if dts else None
    return ev, rows, depth, depth_t


def bench(n_events: int = 5_000_000, repeats: int = 3, bag: str | None = None, files: int = 100) -> dict:
    """Decode rates of the AEDAT 3.1 reader and the EVT3 decoder, and the time to index and
    load a ``files``-file DVS-Gesture-layout release before and after it is cached."""
    import tempfile

    from .readers.aedat import read_aedat31
    from .readers.evt3 import Evt3Decoder, encode_evt3
    from .types import EVENT_DTYPE
    from .writers import write_aedat31

    rng = np.random.default_rng(0)
    ev = np.zeros(n_events, EVENT_DTYPE)
    ev["x"], ev["y"] = rng.integers(0, 128, n_events), rng.integers(0, 128, n_events)
    ev["p"] = rng.integers(0, 2, n_events)
    ev["t"] = np.cumsum(rng.integers(0, 3, n_events))
    res: dict = {"events": n_events}
    with tempfile.TemporaryDirectory() as d:
        p = write_aedat31(Path(d) / "bench.aedat", ev)
        best = min(_timed(lambda: read_aedat31(p, sensor_size=(128, 128))) for _ in range(repeats))
        res["aedat31_Mev_s"] = round(n_events / best / 1e6, 1)
    # EVT3 as a sensor writes it (time and row words on change, vectors where events share a
    # row block), ~8 events per microsecond at random pixels of a 640x480 sensor
    big = np.zeros(n_events, EVENT_DTYPE)
    big["x"], big["y"] = rng.integers(0, 640, n_events), rng.integers(0, 480, n_events)
    big["p"], big["t"] = rng.integers(0, 2, n_events), np.sort(rng.integers(0, n_events // 8, n_events))
    big = np.sort(big, order=["t", "y", "p", "x"])
    buf = encode_evt3(big, compact=True)
    res["evt3_decoder"] = "native" if Evt3Decoder().lib is not None else "numpy"
    best = min(_timed(lambda: Evt3Decoder().decode(buf)) for _ in range(repeats))
    res["evt3_Mev_s"] = round(n_events / best / 1e6, 1)
    if res["evt3_decoder"] == "native":
        best = min(_timed(lambda: Evt3Decoder(native=False).decode(buf)) for _ in range(repeats))
        res["evt3_numpy_Mev_s"] = round(n_events / best / 1e6, 1)
    res["evt3_words_per_event"] = round(len(buf) / 2 / n_events, 2)
    if bag:
        res.update(_bench_bag(Path(bag), repeats))
    res.update(_bench_release(files))
    return res


def _bench_bag(path: Path, repeats: int) -> dict:
    """EVT3 decode rate on the packets of a real bag (message by message, state carried)."""
    from rosbags.highlevel import AnyReader

    from .readers.evt3 import Evt3Decoder
    from .readers.rosbag import PACKET_TYPES

    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.msgtype in PACKET_TYPES]
        bufs = [np.asarray(r.deserialize(raw, c.msgtype).events, np.uint8) for c, _, raw in r.messages(conns)]

    def stream(native=None):  # as read_bag decodes: the packets' bytes in order, one decoder
        return len(Evt3Decoder(native).decode(np.concatenate(bufs))[0])

    def per_message():  # as a live subscriber would: one call per message, state carried
        dec = Evt3Decoder()
        return sum(len(dec.decode(b)[0]) for b in bufs)

    n = stream()
    assert per_message() == n == stream(False)
    best = min(_timed(stream) for _ in range(repeats))
    best_np = min(_timed(lambda: stream(False)) for _ in range(repeats))
    best_msg = min(_timed(per_message) for _ in range(repeats))
    return {"bag_events": n, "bag_messages": len(bufs), "bag_evt3_Mev_s": round(n / best / 1e6, 1),
            "bag_evt3_numpy_Mev_s": round(n / best_np / 1e6, 1),
            "bag_evt3_per_message_Mev_s": round(n / best_msg / 1e6, 1),
            "bag_words_per_event": round(sum(len(b) for b in bufs) / 2 / max(n, 1), 2)}


def _bench_release(files: int, events_per_file: int = 100_000, rows: int = 10) -> dict:
    """Index and load a generated DVS-Gesture-layout release, then load it again from the cache."""
    import tempfile

    from . import load_dataset
    from .sources import index
    from .types import EVENT_DTYPE
    from .writers import write_aedat31, write_labels_csv

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "DvsGesture"
        root.mkdir()
        span = 6_000_000
        for k in range(files):
            ev = np.zeros(events_per_file, EVENT_DTYPE)
            ev["x"], ev["y"] = rng.integers(0, 128, events_per_file), rng.integers(0, 128, events_per_file)
            ev["p"], ev["t"] = rng.integers(0, 2, events_per_file), np.sort(rng.integers(0, span, events_per_file))
            name = f"user{k // len(LIGHTS) + 1:02d}_{LIGHTS[k % len(LIGHTS)]}"
            write_aedat31(root / f"{name}.aedat", ev)
            step = span // rows
            write_labels_csv(root / f"{name}_labels.csv",
                             [(1 + i % 11, i * step, (i + 1) * step - 1000) for i in range(rows)])
        cfg = _data_cfg("dvs_gesture", str(root), ["val_subjects=[]"])  # users 01-.. only: no validation users
        t_index = _timed(lambda: index(cfg))
        cache = Path(d) / "cache"
        first = _timed(lambda: load_dataset(cfg, cache, progress=False))
        again = min(_timed(lambda: load_dataset(cfg, cache, progress=False)) for _ in range(3))
    return {"release_files": files, "release_samples": files * rows, "index_s": round(t_index, 3),
            "first_load_s": round(first, 3), "cached_load_s": round(again, 4),
            "cached_speedup": round(first / again, 1)}


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m snnstudy.data", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("inspect", help="summarise one file (JSON)")
    p.add_argument("path")
    p.add_argument("--event-topic")
    p.add_argument("--depth-topic")
    p.add_argument("--sensor-size", metavar="W,H", help="the camera's width,height (checked against the events)")
    p = sub.add_parser("index", help="count the samples of a release (JSON)")
    p.add_argument("root")
    p.add_argument("--dataset", required=True, help="dvs_gesture | utd_mhad | utd_kinect2 | rosbag")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a data key")
    p = sub.add_parser("export", help="write the synthetic dataset in a real layout")
    p.add_argument("out")
    p.add_argument("--format", required=True, choices=["dvs_gesture", "utd_mhad", "rosbag1", "rosbag2"])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a synthetic key")
    p.add_argument("--debug", metavar="PRESET", help="apply conf/debug/PRESET.yaml's data keys first (smoke)")
    p.add_argument("--cache-dir", default=os.environ.get("SNNSTUDY_CACHE_DIR", "~/.cache/snnstudy"))
    p = sub.add_parser("bench", help="decode rates in M events/s")
    p.add_argument("--events", type=int, default=5_000_000)
    p.add_argument("--bag", help="also time EVT3 decoding on this bag's EventPacket messages")
    p.add_argument("--files", type=int, default=100, help="files in the generated release (index / cache)")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "inspect":
            size = tuple(int(v) for v in a.sensor_size.split(",")) if a.sensor_size else None
            if size is not None and (len(size) != 2 or min(size) < 1):
                raise ValueError(f"--sensor-size {a.sensor_size}: give width,height, e.g. 128,128")
            res = inspect(a.path, a.event_topic, a.depth_topic, size)
        elif a.cmd == "index":
            from .sources import index

            res = index(_data_cfg(a.dataset, a.root, a.set))
        elif a.cmd == "export":
            res = export(a.format, Path(a.out), a.set, Path(a.cache_dir).expanduser(), debug=a.debug)
            res["train"] = "python -m snnstudy " + ("+debug=" + a.debug + " " if a.debug else "") + " ".join(
                _quote(o) for o in res["overrides"])
        else:
            res = bench(a.events, bag=a.bag, files=a.files)
    except (DataFormatError, ValueError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # unreadable (permission, missing, I/O): one line naming the file
        msg = f"{exc.filename}: {exc.strerror or exc}" if exc.filename is not None else str(exc)
        print(f"error: {msg}", file=sys.stderr)
        return 2
    try:
        print(json.dumps(res, indent=1), flush=True)
    except BrokenPipeError:  # `inspect FILE | head`: the reader has what it wanted
        _quiet_closed_stdout()
    return 0


def _quiet_closed_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not raise again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


if __name__ == "__main__":
    sys.exit(main())
