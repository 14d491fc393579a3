"""Pieces the event-file readers share: the memory-mapped file, and what a file held besides its
events (kept apart so that the AEDAT 4 and RAW readers need not import the AEDAT 2/3.1 one)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .evt3 import TRIGGER_DTYPE


@dataclass
class AedatInfo:
    """What was found besides the events: enough for ``inspect`` and for error reports."""

    version: str
    header: list[str]
    width: int
    height: int
    packets: int = 0
    skipped_packets: dict[int, int] = field(default_factory=dict)  # event type -> count
    truncated: bool = False
    size_from: str = "file header"  # where width x height came from (inspect says so)
    # external / special events on the events' clock (AEDAT 2.0 DVS128 special events: p=1, id=0)
    triggers: np.ndarray = field(default_factory=lambda: np.zeros(0, TRIGGER_DTYPE))


class MappedFile:
    """The file's bytes memory-mapped (no copy of a large file); ``b""`` for an empty file."""

    def __init__(self, f):
        import mmap
        import os

        size = os.fstat(f.fileno()).st_size
        self.map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None

    def __enter__(self):
        return self.map if self.map is not None else b""

    def __exit__(self, *exc):
        if self.map is not None:
            try:
                self.map.close()
            except BufferError:  # views still held by an error's traceback: GC closes it
                pass
