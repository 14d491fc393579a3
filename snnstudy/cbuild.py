"""Small C kernels, kept as ``.c`` files beside the module that loads them, compiled on first use
with the system's C compiler and loaded with ctypes.

Why not a compiled extension: nothing is built at install time, no torch or Python headers are
needed, and no dependency is added. Callers keep numpy/torch fallbacks that compute the same
values (the tests run both).

Failures are never silent. A failed build or load is logged (``logging.warning``) with the
compiler's first lines of output, which name the real ``.c`` file and line, and the fallback
taken. With ``SNNSTUDY_REQUIRE_NATIVE=1`` it raises :class:`NativeBuildError` instead (CI sets
it, so a broken kernel cannot hide behind a fallback and skipped tests). ``SNNSTUDY_NATIVE=0``
chooses the fallbacks deliberately: no build, no warning, no error.

Vector levels: a library can be built once per x86-64 level (:data:`ISA_LEVELS`), each with the
whole library compiled for it; :func:`isa_level` picks the best one this CPU runs (from the
kernel's CPU flags), or the one ``SNNSTUDY_ISA=baseline|avx2|avx512`` forces. Why whole
libraries rather than ``target_clones``: OpenMP's outlined loop bodies and every inlined helper
get the level too, and a forced level can be tested on a CPU that has more.

Libraries are cached under ``$SNNSTUDY_CACHE_DIR/native``, keyed by the content of the sources
(and the headers beside them), the compiler and the flags. Each is written to a temporary file
that is then renamed into place, so concurrent first uses never see half a library, and ends
with a SHA-256 of itself. A cached library that is damaged (dlopen of a truncated one can kill
the process with SIGBUS rather than fail) or fails to load is rebuilt once, then reported.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from snnstudy.errors import StopError

log = logging.getLogger(__name__)

#: every build: warnings are errors, so the kernels stay clean under ``-Wall``
BASE_FLAGS = ("-Wall", "-Werror", "-shared", "-fPIC")
#: compiler output lines quoted in a warning or error
MESSAGE_LINES = 20
BUILD_TIMEOUT_S = 300
_TRAILER = b"snnstudy-native-sha256:"  # then the 32-byte digest of everything before it


#: x86-64 vector levels, lowest first: the compiler flags of each and the CPU flags it needs
#: (as /proc/cpuinfo names them). avx2 is x86-64-v3 and avx512 x86-64-v4, spelled out so that
#: older compilers take them.
ISA_LEVELS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "baseline": ((), ()),
    "avx2": (("-mavx", "-mavx2", "-mfma", "-mbmi", "-mbmi2", "-mf16c", "-mlzcnt", "-mpopcnt", "-mmovbe"),
             ("avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "abm", "popcnt", "movbe")),
    "avx512": (("-mavx", "-mavx2", "-mfma", "-mbmi", "-mbmi2", "-mf16c", "-mlzcnt", "-mpopcnt", "-mmovbe",
                "-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mavx512cd"),
               ("avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "abm", "popcnt", "movbe",
                "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512cd")),
}
ISA_ENV = "SNNSTUDY_ISA"


class NativeBuildError(StopError, RuntimeError):
    """A native library that could not be built or loaded (raised under SNNSTUDY_REQUIRE_NATIVE=1)."""


class IsaError(StopError, ValueError):
    """SNNSTUDY_ISA names an unknown level, or one this CPU cannot run."""


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), or what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_isa_levels() -> list[str]:
    """The levels this CPU runs, lowest first (only baseline off x86-64 Linux)."""

    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ["baseline"]
    flags = _cpu_flags()
    return [name for name, (_, need) in ISA_LEVELS.items() if set(need) <= flags]


def isa_level() -> str:
    """The level to load: ``$SNNSTUDY_ISA`` if set (checked against the CPU), else the best one."""
    have = cpu_isa_levels()
    forced = os.environ.get(ISA_ENV, "").strip().lower()
    if not forced:
        return have[-1]
    if forced not in ISA_LEVELS:
        raise IsaError(f"{ISA_ENV}={forced!r} is not a vector level: use one of {', '.join(ISA_LEVELS)}")
    if forced not in have:
        raise IsaError(f"{ISA_ENV}={forced} needs CPU flags this CPU lacks "
                       f"({', '.join(sorted(set(ISA_LEVELS[forced][1]) - _cpu_flags()))}); "
                       f"it runs {', '.join(have)}")
    return forced


def isa_flags(level: str) -> tuple[str, ...]:
    """The compiler flags of ``level``, plus ``-DSNN_ISA=<index>`` for the sources to see it."""

    index = list(ISA_LEVELS).index(level)
    machine = ISA_LEVELS[level][0] if platform.machine().lower() in ("x86_64", "amd64") else ()
    return (*machine, f"-DSNN_ISA={index}")


def cache_dir() -> Path:
    """Built libraries live beside the dataset cache (``$SNNSTUDY_CACHE_DIR``)."""
    return Path(os.environ.get("SNNSTUDY_CACHE_DIR") or "~/.cache/snnstudy").expanduser() / "native"


def enabled() -> bool:
    return os.environ.get("SNNSTUDY_NATIVE", "1") != "0"


def required() -> bool:
    return os.environ.get("SNNSTUDY_REQUIRE_NATIVE", "0") == "1"


def command(sources: Sequence[Path], output: Path | str, flags: Sequence[str]) -> list[str]:
    """The compiler command line that builds ``sources`` into the shared library ``output``."""
    cc = os.environ.get("CC", "cc")
    return [cc, *BASE_FLAGS, *flags, "-o", str(output), *(str(s) for s in sources), "-lm"]


def _inputs(sources: Sequence[Path]) -> list[Path]:
    """The sources and every header in their folders (what an ``#include "..."`` may read)."""
    headers = {h for s in sources for h in s.parent.glob("*.h")}
    return [*sources, *sorted(headers)]


def cache_key(sources: Sequence[Path], flags: Sequence[str]) -> str:
    h = hashlib.sha256("\0".join(command((), "", flags)).encode())
    for path in _inputs(sources):
        h.update(b"\0" + path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def library_path(name: str, sources: Sequence[Path], flags: Sequence[str]) -> Path:
    return cache_dir() / f"{name}_{cache_key(sources, flags)}.so"


def _intact(path: Path) -> bool:
    """Whether ``path`` ends with the checksum of its own content (written by ``_build``)."""
    data = path.read_bytes()
    n = len(_TRAILER) + 32
    return len(data) > n and data[-n:-32] == _TRAILER and hashlib.sha256(data[:-n]).digest() == data[-32:]


def _build(sources: Sequence[Path], target: Path, flags: Sequence[str]) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        cmd = command(sources, tmp, flags)
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
        except FileNotFoundError as e:
            raise NativeBuildError(f"no C compiler: {cmd[0]!r} not found (set CC)") from e
        except subprocess.TimeoutExpired as e:
            raise NativeBuildError(f"`{' '.join(cmd)}` took over {BUILD_TIMEOUT_S} s") from e
        if proc.returncode != 0:
            lines = (proc.stderr + proc.stdout).strip().splitlines()
            more = f"\n[... {len(lines) - MESSAGE_LINES} more lines]" if len(lines) > MESSAGE_LINES else ""
            raise NativeBuildError(f"`{' '.join(cmd)}` exited with status {proc.returncode}:\n"
                                   + "\n".join(lines[:MESSAGE_LINES]) + more)
        data = tmp.read_bytes()
        with tmp.open("ab") as f:  # the loader ignores bytes past the ELF's segments
            f.write(_TRAILER + hashlib.sha256(data).digest())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def _load_or_rebuild(sources: Sequence[Path], target: Path, flags: Sequence[str]) -> ctypes.CDLL:
    problem = None
    if target.exists():
        if _intact(target):
            try:
                return ctypes.CDLL(str(target))
            except OSError as e:
                problem = f"fails to load ({e})"
        else:
            problem = "is damaged (truncated or overwritten: its checksum does not match)"
        log.warning("native library %s %s; rebuilding it", target, problem)
    _build(sources, target, flags)
    try:
        return ctypes.CDLL(str(target))
    except OSError as e:
        raise NativeBuildError(f"{target} was {'rebuilt' if problem else 'built'} but fails to load: {e}") from e


def load(name: str, sources: Sequence[Path | str], flags: Sequence[str] = ("-O2",),
         fallback: str = "the pure-Python path") -> ctypes.CDLL | None:
    """The library built from the ``.c`` files ``sources``, or None: disabled (``SNNSTUDY_NATIVE=0``)
    or it cannot be built or loaded (logged, naming ``fallback``; an error under
    ``SNNSTUDY_REQUIRE_NATIVE=1``)."""
    if not enabled():
        return None
    paths = [Path(s) for s in sources]
    try:
        return _load_or_rebuild(paths, library_path(name, paths, flags), flags)
    except (NativeBuildError, OSError) as e:
        what = f"native library {name} ({', '.join(str(p) for p in paths)})"
        if required():
            raise NativeBuildError(f"{what} is unavailable and SNNSTUDY_REQUIRE_NATIVE=1: {e}") from e
        log.warning("%s is unavailable, falling back to %s: %s", what, fallback, e)
        return None
