"""The EVT3 state machine in C (``csrc/evt3.c``), compiled on first use by ``snnstudy.cbuild``
and loaded with ctypes: no build step at install time and no new dependency.

Where no compiler is found, the build fails (logged; an error under
``SNNSTUDY_REQUIRE_NATIVE=1``) or ``SNNSTUDY_NATIVE=0``, ``lib()`` returns None and
:class:`~snnstudy.data.readers.evt3.Evt3Decoder` uses its vectorised numpy path, which gives the
same events (the tests check both against a plain-Python reference).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from snnstudy import cbuild

SOURCES = (Path(__file__).with_name("csrc") / "evt3.c",)

_LIB = None
_TRIED = False


def lib():
    """The loaded decoder, or None (SNNSTUDY_NATIVE=0, or it cannot be built: logged)."""
    global _LIB, _TRIED
    if _TRIED:
        return _LIB
    handle = cbuild.load("snnstudy_evt3", SOURCES, fallback="the numpy EVT3 decoder")
    _TRIED = True  # not before: under SNNSTUDY_REQUIRE_NATIVE=1 every call raises again
    if handle is None:
        return None
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    handle.evt3_decode.argtypes = [p, i64, p, i64, p, p, i64, p, p, p, i64, p]
    handle.evt3_decode.restype = i64
    _LIB = handle
    return _LIB
