"""The one sample store: decoded or generated recordings in HDF5, memory-mapped on load.

Every source caches through it (the synthetic generator too). A store file holds *entries*, one
per source file (or per generated recording); an entry holds that file's samples, each a few
arrays (events, depth, depth_t_us) with their attributes, or the reason the file is skipped.

- **Written as it goes.** Each entry is appended and flushed when its file is decoded, so no
  second copy of a release is ever held in memory, and an interrupted build resumes where it
  stopped: the next load finds the entries that are missing and produces only those.
- **Checked on load.** Each dataset carries a CRC-32 of its bytes (and each entry one of its
  attributes), verified when the store is opened; HDF5's own metadata checksums
  (``libver="latest"``) catch a damaged header. A damaged entry is rebuilt with a warning; a
  file HDF5 cannot open is rebuilt whole. (HDF5's fletcher32 filter would need chunked
  storage, which cannot be memory-mapped.)
- **Memory-mapped.** Datasets are contiguous and uncompressed, so a load maps them
  copy-on-write instead of reading them: worker processes share the pages, and a change to a
  loaded array never reaches the file.
- **Safe to share.** A lock file serialises building and checking between processes (for
  example two study workers starting at once); the second one waits, then maps what the first
  wrote.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

STORE_VERSION = 3
_BLOCK = 16 << 20  # bytes read at a time when checking a dataset

Arrays = dict[str, np.ndarray]
Stored = tuple[dict, Arrays]  # one sample: json-able attributes, named arrays


class StoreWarning(UserWarning):
    """A cache entry or file was damaged and is being rebuilt."""


@dataclass
class Skipped:
    """What ``produce`` yields for a file with a content fault: cached, so not read again."""

    reason: str


@dataclass
class Entry:
    name: str
    skip: str | None = None
    # per sample: attributes, and {array name: (file offset or None if empty, dtype, shape)}
    samples: list[tuple[dict, dict[str, tuple[int | None, np.dtype, tuple]]]] = field(default_factory=list)


def _crc(arr: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))


def _crc_text(text: str) -> int:
    return zlib.crc32(text.encode())


class SampleStore:
    """One HDF5 file of entries; ``identity`` (json-able) names what it was built from."""

    def __init__(self, path: str | Path, identity: dict):
        self.path = Path(path)
        self.identity = json.dumps(identity, sort_keys=True, default=str)
        self._mm: np.memmap | None = None

    # -------------------------------------------------------------------------------- public

    def fill(self, names: Sequence[str], produce: Callable[[list[str]], Iterable[tuple[str, list[Stored] | Skipped]]]
             ) -> dict[str, Entry]:
        """The intact entries among ``names``; the missing or damaged ones come from
        ``produce(todo)``, which yields ``(name, samples or Skipped)`` one entry at a time (an
        entry it does not yield, e.g. a file that could not be read just now, stays missing
        and is asked for again next time)."""
        from filelock import FileLock, Timeout

        self.path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(self.path) + ".lock")
        try:
            lock.acquire(timeout=1)
        except Timeout:
            log.info("waiting for %s: another process is writing it", self.path)
            lock.acquire()
        try:
            have, bad, reset = self._scan(names)
            todo = [n for n in names if n not in have]
            if todo:
                with self._writer(bad, reset) as (f, fresh):
                    if fresh:
                        have, todo = {}, list(names)
                    written = 0
                    for name, item in produce(todo):
                        have[name] = self._put(f, name, item)
                        f.flush()
                        written += 1
                log.info("%s: %d of %d entries written, %.0f MB", self.path, written, len(todo),
                         self.path.stat().st_size / 1e6)
        finally:
            lock.release()
        self._mm = None  # map the file as it is now
        return have

    def arrays(self, entry: Entry) -> list[tuple[dict, Arrays]]:
        """The entry's samples with their arrays memory-mapped (copy-on-write)."""
        out = []
        for attrs, where in entry.samples:
            arrs = {}
            for key, (offset, dtype, shape) in where.items():
                if offset is None:
                    arrs[key] = np.zeros(shape, dtype)
                    continue
                if self._mm is None:
                    self._mm = np.memmap(self.path, dtype=np.uint8, mode="c")
                n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                arrs[key] = self._mm[offset : offset + n].view(dtype).reshape(shape)
            out.append((attrs, arrs))
        return out

    # -------------------------------------------------------------------------------- checking

    def _scan(self, names: Sequence[str]) -> tuple[dict[str, Entry], list[str], bool]:
        """(intact entries, damaged entry names, whether the whole file must be rebuilt)."""
        if not self.path.exists():
            return {}, [], False
        import h5py

        try:
            with h5py.File(self.path, "r") as f, open(self.path, "rb") as raw:
                if int(f.attrs.get("store_version", 0)) != STORE_VERSION or f.attrs.get("identity") != self.identity:
                    self._warn(f"cache {self.path} was written by another version or config; rebuilding it")
                    return {}, [], True
                have, bad = {}, []
                for name in names:
                    if name not in f:
                        continue
                    try:
                        have[name] = self._check(f[name], name, raw.fileno())
                    except (OSError, KeyError, ValueError, TypeError) as exc:
                        self._warn(f"cache {self.path}: entry {name} is damaged ({exc}); rebuilding it")
                        bad.append(name)
                return have, bad, False
        except (OSError, KeyError, ValueError, RuntimeError) as exc:  # truncated, or its metadata is damaged
            self._warn(f"cache {self.path} is unreadable ({exc}); rebuilding it")
            return {}, [], True

    def _check(self, g, name: str, fd: int) -> Entry:
        if not g.attrs.get("complete", False):
            raise ValueError("written only in part")
        meta = g.attrs["meta"]
        if _crc_text(meta) != int(g.attrs["meta_crc"]):
            raise ValueError("its attributes fail their checksum")
        meta = json.loads(meta)
        if meta.get("skip") is not None:
            return Entry(name, skip=meta["skip"])
        entry = Entry(name)
        for i, attrs in enumerate(meta["samples"]):
            where = {}
            for key in meta["arrays"][i]:
                ds = g[f"{i}/{key}"]
                if ds.chunks is not None or ds.compression is not None:
                    raise ValueError(f"{i}/{key} is not contiguous")
                dtype, shape = ds.dtype, tuple(ds.shape)
                nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                offset = ds.id.get_offset()
                if nbytes and (offset is None or ds.id.get_storage_size() != nbytes):
                    raise ValueError(f"{i}/{key} has no storage of {nbytes} bytes")
                if _crc_fd(fd, offset, nbytes) != int(ds.attrs["crc32"]):
                    raise ValueError(f"{i}/{key} fails its checksum")
                where[key] = (offset if nbytes else None, dtype, shape)
            entry.samples.append((attrs, where))
        return entry

    # -------------------------------------------------------------------------------- writing

    @contextmanager
    def _writer(self, bad: list[str], reset: bool) -> Iterator[tuple[object, bool]]:
        import h5py

        fresh = reset or not self.path.exists()
        f = None
        if not fresh:
            try:
                f = h5py.File(self.path, "a", libver="latest")
                for name in bad:
                    del f[name]
            except (OSError, KeyError, ValueError) as exc:
                self._warn(f"cache {self.path}: cannot remove damaged entries ({exc}); rebuilding it whole")
                if f is not None:
                    f.close()
                f, fresh = None, True
        if fresh:
            self.path.unlink(missing_ok=True)
            f = h5py.File(self.path, "w", libver="latest")
            f.attrs["store_version"] = STORE_VERSION
            f.attrs["identity"] = self.identity
        try:
            yield f, fresh
        finally:
            f.close()

    def _put(self, f, name: str, item: list[Stored] | Skipped) -> Entry:
        if name in f:  # left over from an interrupted write
            del f[name]
        g = f.create_group(name)
        entry = Entry(name)
        if isinstance(item, Skipped):
            meta = {"skip": item.reason}
            entry.skip = item.reason
        else:
            meta = {"samples": [], "arrays": []}
            for i, (attrs, arrs) in enumerate(item):
                where = {}
                for key, arr in arrs.items():
                    arr = np.ascontiguousarray(arr)
                    ds = g.create_dataset(f"{i}/{key}", data=arr)
                    ds.attrs["crc32"] = _crc(arr)
                    offset = ds.id.get_offset() if arr.size else None
                    where[key] = (offset, ds.dtype, tuple(arr.shape))
                meta["samples"].append(attrs)
                meta["arrays"].append(list(arrs))
                entry.samples.append((attrs, where))
        text = json.dumps(meta, default=_jsonable)
        g.attrs["meta"] = text
        g.attrs["meta_crc"] = _crc_text(text)
        g.attrs["complete"] = True  # last: an entry cut short by a crash is rebuilt
        entry.samples = [(json.loads(json.dumps(a, default=_jsonable)), w) for a, w in entry.samples]
        return entry

    def _warn(self, message: str):
        warnings.warn(message, StoreWarning, stacklevel=3)


def _crc_fd(fd: int, offset: int | None, nbytes: int) -> int:
    crc, done = 0, 0
    while done < nbytes:
        chunk = os.pread(fd, min(_BLOCK, nbytes - done), offset + done)
        if not chunk:
            raise ValueError(f"ends {nbytes - done} bytes early")
        crc = zlib.crc32(chunk, crc)
        done += len(chunk)
    return crc


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple | np.ndarray):
        return list(v)
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")
