"""Decompression of a bag bounded by the bytes it really holds.

rosbags decompresses each chunk (ROS1 bz2 / lz4, MCAP zstd / lz4) and each message of a rosbag2
bag in ``message`` compression mode whole, with no bound: a few KB of bz2 or zstd decompress to
gigabytes. Here the sizes a file's chunks declare are summed before anything is decompressed, and
may reach at most :data:`MAX_COMPRESSION` times the file's size (:data:`SMALL` at least); each
chunk then decompresses only up to the size it declares, since more is corruption or a bomb. A
bag whose whole storage files are compressed (``file`` mode) is refused: rosbags would decompress
them to disk unbounded before anything could be checked.
"""

from __future__ import annotations

import bz2
import os
from functools import partial
from pathlib import Path

from .errors import DataFormatError

#: How many times its own size a bag may decompress to: bz2 or zstd event and depth data shrink
#: tenfold, not a thousandfold (hdf5.MAX_COMPRESSION is the same bound for HDF5 files).
MAX_COMPRESSION = 1000
#: What any bag may decompress to, however small (a test bag of blank depth frames shrinks more).
SMALL = 64 * 2**20

#: Chunk records in an MCAP file (op code, then the record's length), and where in the record
#: the uncompressed size is (after the first and last message times).
MCAP_CHUNK, MCAP_RECORD_HEAD, MCAP_SIZE_AT = 0x06, 9, 9 + 16


def budget(nbytes: int) -> int:
    """The most a file of ``nbytes`` may decompress to."""
    return max(SMALL, MAX_COMPRESSION * nbytes)


def check_declared(path: str | Path, declared: int, nbytes: int, what: str = "its chunks") -> None:
    """A DataFormatError naming ``path`` when ``declared`` bytes exceed a file of ``nbytes``' budget."""
    if declared > budget(nbytes):
        raise DataFormatError(path, f"{what} declare {declared / 2**20:.1f} MiB decompressed, more than "
                                    f"{MAX_COMPRESSION} times the {nbytes} bytes the file holds (corrupt, or a "
                                    "decompression bomb)")


def _decompressor(kind: str):
    if kind == "bz2":
        return bz2.BZ2Decompressor()
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor()
    if kind == "zstd":
        try:
            from compression import zstd
        except ImportError:  # before Python 3.14 (rosbags depends on the backport then)
            from backports import zstd
        return zstd.ZstdDecompressor()
    raise ValueError(f"compression {kind!r} is not supported")


def decompress(kind: str, data: bytes, limit: int, what: str, allowed: str = "it declares") -> bytes:
    """``data`` decompressed, as rosbags would (bz2 and zstd: every concatenated stream; lz4: the
    first frame), but stopped with a ValueError about ``what`` once it passes ``limit`` bytes
    (``allowed`` says whose limit that is)."""
    out: list[bytes] = []
    n = 0
    while True:
        d = _decompressor(kind)
        piece = d.decompress(data, max_length=limit + 1 - n)
        n += len(piece)
        out.append(piece)
        if n > limit:
            raise ValueError(f"{what} decompresses to more than the {limit} bytes {allowed} (corrupt, or a "
                             "decompression bomb)")
        if not d.eof:
            raise ValueError(f"{what} ends inside its {kind} stream (truncated)")
        data = d.unused_data
        if not data or kind == "lz4":
            return b"".join(out)


def bound_ros1(path: Path, reader) -> None:
    """Each compressed chunk of an open rosbags ROS1 reader decompressed within the size its
    header declares, and the chunks' sizes together within the file's budget."""
    from rosbags.rosbag1.reader import Header, RecordType

    bio = reader.bio
    nbytes = os.fstat(bio.fileno()).st_size
    total = 0
    for pos, chunk in reader.chunks.items():
        bio.seek(pos)
        header = Header.read(bio, RecordType.CHUNK)
        kind = header.get_string("compression")
        if kind == "none":  # the file's own bytes
            continue
        size = header.get_uint32("size")
        total += size
        check_declared(path, total, nbytes)
        reader.chunks[pos] = chunk._replace(decompressor=partial(_ros1_chunk, path, pos, kind, size))


def _ros1_chunk(path: Path, pos: int, kind: str, size: int, data: bytes) -> bytes:
    try:
        return decompress(kind, data, size, f"the chunk at byte {pos}")
    except ValueError as exc:
        raise DataFormatError(path, str(exc)) from None


def install_mcap() -> None:
    """rosbags' MCAP chunk decompressors replaced by ones that stop past the chunk's declared size
    (rosbags refuses a chunk of another size anyway, but only after decompressing all of it)."""
    from rosbags.rosbag2 import storage_mcap

    for kind in ("lz4", "zstd"):
        storage_mcap.DECOMPRESSORS[kind] = partial(_mcap_chunk, kind)


def _mcap_chunk(kind: str, data: bytes, size: int) -> bytes:
    return decompress(kind, data, size, f"an MCAP {kind} chunk")


def mcap_declared(path: Path) -> int:
    """The uncompressed sizes an MCAP file's chunk records declare, summed: each record's head
    read in place, nothing decompressed."""
    total = 0
    with open(path, "rb") as f:
        n = os.fstat(f.fileno()).st_size
        pos = 8  # the magic
        while pos + MCAP_RECORD_HEAD <= n:
            f.seek(pos)
            head = f.read(MCAP_SIZE_AT + 8)
            if head[0] == MCAP_CHUNK and len(head) == MCAP_SIZE_AT + 8:
                total += int.from_bytes(head[MCAP_SIZE_AT:], "little")
            pos += MCAP_RECORD_HEAD + int.from_bytes(head[1:MCAP_RECORD_HEAD], "little")
    return total


def check_mcap_files(path: Path, files) -> None:
    """Each MCAP file's chunk records within its budget, before rosbags opens it (an MCAP file
    without a summary has every chunk decompressed as it opens)."""
    for f in files:
        check_declared(path, mcap_declared(f), f.stat().st_size, f"the chunks of {f.name}")


def check_mcap_index(path: Path, reader) -> None:
    """The chunks an open bag's MCAP summaries list (which rosbags decompresses by) within their
    files' budgets."""
    from rosbags.rosbag2.storage_mcap import McapReader

    for r in reader.readers:
        storage = getattr(r, "storage", None)
        for s in getattr(storage, "storages", [storage]):
            if isinstance(s, McapReader):
                declared = sum(c.uncompressed_size for c in s.chunks if c.compression)
                check_declared(path, declared, os.fstat(s.bio.fileno()).st_size,
                               f"the chunks the summary of {Path(s.path).name} lists")


def compression_mode(folder: Path) -> str:
    """The ``compression_mode`` of a rosbag2 folder's metadata.yaml ('' when none or unreadable:
    rosbags then reports the metadata itself)."""
    from ruamel.yaml import YAML

    try:
        meta = YAML(typ="safe").load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return str(meta.get("compression_mode") or "").lower()
    except Exception:
        return ""


def bounded_messages(storage, messages, connections, start, stop):
    """The messages of a rosbag2 directory reader in ``message`` compression mode, each
    decompressed here (rosbags' own ``messages`` hands them over compressed meanwhile), all of
    them together within the budget of the bag's storage files."""
    nbytes = sum(os.stat(s.path).st_size for s in storage.storages)
    left = budget(nbytes)
    allowed = f"left of the {left / 2**20:.0f} MiB its {nbytes} bytes may decompress to"
    meta = storage.metadata
    storage.metadata = meta._replace(compression_mode=None)
    try:
        for conn, t, data in messages(connections, start, stop):
            raw = decompress("zstd", data, left, f"the message at {t} ns", allowed)
            left -= len(raw)
            yield conn, t, raw
    finally:
        storage.metadata = meta
