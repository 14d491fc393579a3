"""Readers of the real datasets' files; each returns numpy arrays and raises
:class:`DataFormatError` (naming the file) on input it cannot trust."""

from __future__ import annotations

from pathlib import Path

from .errors import DataFormatError

__all__ = ["DataFormatError", "sniff"]


def sniff(path: str | Path) -> str:
    """The format of a file or folder from its content: aedat2, aedat3.1, mat_v5, mat_v7.3,
    rosbag1, rosbag2, labels_csv."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(path, "no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "rosbag2"
        raise DataFormatError(path, "a directory that is not a rosbag2 folder (no metadata.yaml)")
    with open(path, "rb") as f:
        head = f.read(600)
    if head.startswith(b"#!AER-DAT"):
        ver = head[9:].split(b"\n", 1)[0].strip().decode("latin-1")
        return "aedat" + ver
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
