"""Which bag a path is, and opening it with rosbags: ROS1 ``.bag``; ROS2 folders (with or
without ``metadata.yaml``), lone ``.db3`` / ``.mcap`` files, and files with their magic under
another name.

A ``metadata.yaml`` with an empty ``storage_identifier`` gets the storage of its files from
their magic (``\\x89MCAP``, ``SQLite format 3\\0``) or suffix.
"""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

from . import rosbag_bounds as bounds
from .errors import DataFormatError
from .rosbag_types import _idl_with_includes, typestore_with_event_msgs

MCAP_MAGIC, SQLITE_MAGIC = b"\x89MCAP", b"SQLite format 3\0"
STORAGE_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}


def storage_of(path: Path) -> str | None:
    """'mcap' or 'sqlite3' for a ROS2 storage file, by its magic, else its suffix; None if neither."""
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite3"
    return {v: k for k, v in STORAGE_SUFFIX.items()}.get(path.suffix)


def bag_format(path: Path) -> str:
    """'rosbag1' or 'rosbag2' by layout; rosbag2 is a directory (metadata.yaml) or a lone .db3/.mcap
    (or a file with MCAP / SQLite magic)."""
    if path.is_dir() or path.suffix in (".db3", ".mcap"):
        return "rosbag2"
    with open(path, "rb") as f:
        magic = f.read(16)
    if magic.startswith(MCAP_MAGIC) or magic.startswith(SQLITE_MAGIC):
        return "rosbag2"
    if magic[:13] != b"#ROSBAG V2.0\n":
        raise DataFormatError(path, f"not a ROS1 bag (magic {magic[:13]!r}, expected b'#ROSBAG V2.0\\n')")
    return "rosbag1"


def _storage_by_content(path):
    """rosbags' storage reader for one file of a bag whose metadata names no storage."""
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    kind = storage_of(Path(path))
    if kind is None:
        raise ReaderError(f"{path}: the metadata names no storage, and the file is neither MCAP nor SQLite")
    return McapReader(path) if kind == "mcap" else Sqlite3Reader(path)


def _directory_reader():
    """rosbags' rosbag2 directory reader that also accepts an empty storage identifier, and
    decompresses within bounds (see :mod:`.rosbag_bounds`)."""
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.reader import DirectoryReader

    class InferredStorageReader(DirectoryReader):
        STORAGE_PLUGINS = {**DirectoryReader.STORAGE_PLUGINS, "": _storage_by_content, None: _storage_by_content}

        def open(self):
            if bounds.compression_mode(self.path) == "file":
                raise ReaderError("its storage files are compressed whole (compression_mode: file), which is not "
                                  "read (each would be decompressed to disk with no bound); convert it to a bag "
                                  "without file compression first")
            super().open()

        def messages(self, connections, start=None, stop=None):
            if self.metadata.compression_mode == "message":
                return bounds.bounded_messages(self, super().messages, connections, start, stop)
            return super().messages(connections, start, stop)

    return InferredStorageReader


def transient(exc: BaseException) -> bool:
    """An OS-level fault (permission, missing mount, I/O) rather than bad bag content; a
    decompressor's OSError without an errno (bz2 "Invalid data stream") is content."""
    return isinstance(exc, OSError) and exc.errno is not None


def storage_files(folder: Path) -> list[Path]:
    """The ``.mcap`` / ``.db3`` files of a ROS2 bag folder, in name order."""
    return sorted(p for p in folder.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())


def _mcap_files(path: Path) -> list[Path]:
    """The MCAP files of a ROS2 bag: the bag itself, or those in its folder (by magic or suffix)."""
    files = [path] if path.is_file() else list(path.iterdir())
    return [p for p in files if p.is_file() and storage_of(p) == "mcap"]


@contextmanager
def _open(path: Path):
    """An open AnyReader on the bag, and its format."""
    from rosbags.highlevel import AnyReader

    fmt = bag_format(path)
    with tempfile.TemporaryDirectory(prefix="snnstudy-bag-") as tmp:
        targets = [path]
        with_metadata = path.is_dir() and (path / "metadata.yaml").exists()
        if path.is_dir() and not with_metadata:  # a bag folder whose metadata.yaml is lost
            targets = storage_files(path)
            if not targets:
                raise DataFormatError(path, "a folder with neither metadata.yaml nor .mcap / .db3 files")
        elif fmt == "rosbag2" and path.is_file() and path.suffix not in (".db3", ".mcap"):
            # rosbags picks a lone file's storage by its suffix: give it one through a link
            targets = [Path(tmp) / (path.stem + STORAGE_SUFFIX[storage_of(path)])]
            targets[0].symlink_to(path.resolve())
        bounds.install_mcap()
        try:
            if fmt == "rosbag2":
                bounds.check_mcap_files(path, _mcap_files(path))
            reader = AnyReader(targets, default_typestore=typestore_with_event_msgs(fmt == "rosbag2"))
            if with_metadata:
                reader.readers[0].storage = _directory_reader()(path)
            with _idl_with_includes():
                reader.open()
            try:
                if fmt == "rosbag2":
                    bounds.check_mcap_index(path, reader)
                else:
                    for r in reader.readers:
                        bounds.bound_ros1(path, r)
            except BaseException:
                reader.close()
                raise
        except DataFormatError:
            raise
        except Exception as exc:  # rosbags raises its own error types for corrupt bags
            if transient(exc):
                raise
            raise DataFormatError(path, f"cannot open bag: {exc}") from exc
        try:
            yield reader, fmt
        finally:
            reader.close()


def list_topics(path: str | Path) -> dict[str, str]:
    with _open(Path(path)) as (reader, _):
        return {c.topic: c.msgtype for c in reader.connections}
