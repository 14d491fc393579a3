"""Small C kernels, compiled on first use with the system's C compiler and loaded with ctypes.

Why not a compiled extension: nothing is built at install time, no torch or Python headers are
needed, and no dependency is added. Where no compiler is found, the build fails, or
``SNNSTUDY_NATIVE=0``, ``load`` returns None and callers use their numpy/torch fallbacks, which
compute the same values (the tests run both).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path


def cache_dir() -> Path:
    """Built libraries live beside the dataset cache (``$SNNSTUDY_CACHE_DIR``), keyed by source."""
    return Path(os.environ.get("SNNSTUDY_CACHE_DIR") or "~/.cache/snnstudy").expanduser() / "native"


def enabled() -> bool:
    return os.environ.get("SNNSTUDY_NATIVE", "1") != "0"


def _compile(source: str, target: Path, flags: Sequence[str]) -> None:
    cc = os.environ.get("CC", "cc")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{target.stem}.c"
        src.write_text(source)
        out = Path(tmp) / target.name
        cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(out), str(src), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        os.replace(out, target)  # atomic: concurrent first uses never load a half-written file


def load(source: str, name: str, flags: Sequence[str] = ("-O2",)) -> ctypes.CDLL | None:
    """The library built from ``source`` (cached by its hash and flags), or None."""
    if not enabled():
        return None
    digest = hashlib.sha256((source + "\0" + " ".join(flags)).encode()).hexdigest()[:16]
    target = cache_dir() / f"{name}_{digest}.so"
    try:
        if not target.exists():
            _compile(source, target, flags)
        return ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError):
        return None
