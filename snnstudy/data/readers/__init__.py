"""Readers of the real datasets' files; each returns numpy arrays and raises
:class:`DataFormatError` (naming the file) on input it cannot trust.

:func:`read_event_file` reads any event-camera file we support, whichever its format, so a
data source can take AEDAT 2.0 / 3.1 / 4.0 and Prophesee RAW (EVT 2.0 / 3.0) alike.
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snnstudy.registry import Registry

from .errors import DataFormatError

__all__ = ["DataFormatError", "EventMeta", "EVENT_FORMATS", "read_event_file", "require_regular", "sniff"]

RAW_HEADER_BYTES = 1 << 16  # a Prophesee RAW header is a few hundred bytes; this bounds the sniff


def require_regular(path: Path) -> None:
    """Only regular files are opened: a FIFO, socket or device named like a recording would block
    a read forever (or never end)."""
    if path.exists() and not path.is_file() and not path.is_dir():
        raise DataFormatError(path, "not a regular file (a FIFO, socket or device): not opened")


def sniff(path: str | Path) -> str:
    """The format of a file or folder from its content: aedat2.0, aedat3.1, aedat4.0, raw_evt2,
    raw_evt3, mat_v5, mat_v7.3, rosbag1, rosbag2, labels_csv."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(path, "no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists() or any(p.suffix in (".mcap", ".db3") for p in path.iterdir()):
            return "rosbag2"
        raise DataFormatError(path, "a directory that is not a rosbag2 folder (no metadata.yaml, .mcap or .db3)")
    require_regular(path)
    with open(path, "rb") as f:
        head = f.read(600)
        if head.startswith(b"% "):
            head += f.read(RAW_HEADER_BYTES)
    if head.startswith(b"#!AER-DAT"):
        ver = head[9:].split(b"\n", 1)[0].strip().decode("latin-1")
        return "aedat" + ver
    if head.startswith(b"% "):
        from .prophesee import ENCODINGS, encoding_of, parse_header

        fields, _ = parse_header(path, head)
        if "evt" not in fields and "format" not in fields:
            raise DataFormatError(path, "a '% ' header without an encoding: not a Prophesee RAW file "
                                        "(Prophesee .dat files are not supported)")
        enc = encoding_of(path, fields)
        if enc not in ENCODINGS:
            raise DataFormatError(path, f"Prophesee RAW encoding {enc} is not supported (EVT2 and EVT3 are)")
        return "raw_" + ENCODINGS[enc][0]
    if head.startswith(b"#ROSBAG V2.0"):
        return "rosbag1"
    if head.startswith(b"SQLite format 3\0") or head.startswith(b"\x89MCAP"):
        return "rosbag2"
    if head.startswith(b"MATLAB"):
        from .utd import mat_version

        return "mat_" + mat_version(path)
    if head.startswith(b"class,startTime_usec"):
        return "labels_csv"
    raise DataFormatError(path, f"unknown format (starts with {head[:16]!r})")


@dataclass
class EventMeta:
    """What an event file holds besides its CD events.

    ``triggers`` is a structured array with a field ``t`` on the events' clock, plus ``p``
    (edge value) and ``id`` (channel) for AEDAT 2/3.1 and RAW, or ``type`` (DV's trigger type)
    for AEDAT 4. ``frames`` / ``frame_t_us`` are AEDAT 4's APS frames when asked for. ``info``
    is the format reader's own record (AedatInfo, Aedat4Info, RawInfo).
    """

    path: str
    format: str
    width: int
    height: int
    triggers: np.ndarray
    truncated: bool
    info: object
    frames: np.ndarray | list | None = None
    frame_t_us: np.ndarray | None = None


# sniffed format -> reader(path, sensor_size, frames) -> (events, EventMeta)
EVENT_FORMATS: Registry[Callable] = Registry("event file format", "format")


@EVENT_FORMATS.register("aedat2.0")
@EVENT_FORMATS.register("aedat3.1")
def _read_aedat(path: Path, sensor_size, frames: bool):
    from .aedat import read_aedat

    return read_aedat(path, sensor_size=sensor_size)


@EVENT_FORMATS.register("aedat4.0")
def _read_aedat4(path: Path, sensor_size, frames: bool):
    from .aedat4 import read_aedat4

    return read_aedat4(path, sensor_size, frames=frames)


@EVENT_FORMATS.register("raw_evt2")
@EVENT_FORMATS.register("raw_evt3")
def _read_raw(path: Path, sensor_size, frames: bool):
    from .prophesee import read_raw

    return read_raw(path, sensor_size)


def read_event_file(
    path: str | Path, sensor_size: tuple[int, int] | None = None, frames: bool = False
) -> tuple[np.ndarray, EventMeta]:
    """The CD events (EVENT_DTYPE, sorted by time within the formats' tolerance) and the
    :class:`EventMeta` of an AEDAT 2.0 / 3.1 / 4.0 or Prophesee RAW file, sniffed by content.

    ``sensor_size`` (width, height) is checked against the events; where None the file's own
    size is used (AEDAT 3.1 ``#Source``, AEDAT 4 stream, RAW header; AEDAT 2.0 is DVS128).
    A file that is not an event file, or whose content is implausible, raises
    :class:`DataFormatError` naming the file (a content fault: it will not read next time
    either); a missing file or a permission or I/O error raises the ``OSError`` (a transient
    fault: it may read once fixed).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "no such file or directory", str(path))
    fmt = sniff(path)
    if fmt not in EVENT_FORMATS:
        raise DataFormatError(path, f"not an event file (a {fmt} file; event files are "
                                    f"{', '.join(EVENT_FORMATS.names())})")
    ev, info = EVENT_FORMATS.get(fmt)(path, sensor_size, frames)
    meta = EventMeta(str(path), fmt, int(info.width), int(info.height), info.triggers, bool(info.truncated), info,
                     getattr(info, "frames", None), getattr(info, "frame_t_us", None))
    return ev, meta
