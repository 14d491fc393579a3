"""Masking secrets in any text the project writes: logs, records, saved configs, error lines.

Light on purpose (no MLflow or torch import), so the command line can redact Hydra's own error
line before anything heavy loads.
"""

from __future__ import annotations

import re

MASK = "***"

# scheme://user:password@host, scheme://:password@host (an empty user), user may hold '%'-escapes
_USERINFO = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.-]*://[^:/@\s'\"]*):(?P<pw>[^@\s'\"]*)@")
# ?password=... / &pwd=... in a URL's query, and libpq's key-value form "password=... host=..."
_KEYVALUE = re.compile(r"(?P<head>(?<![A-Za-z0-9_])(?:password|passwd|pwd)\s*=\s*)"
                       r"(?P<pw>'(?:[^'\\]|\\.)*'|[^&\s'\",;]+)", re.IGNORECASE)


def redact(text) -> str:
    """``text`` with every password of a URL or connection string replaced by ``***``."""
    out = _USERINFO.sub(lambda m: f"{m['head']}:{MASK}@" if m["pw"] else m[0], str(text))
    return _KEYVALUE.sub(lambda m: f"{m['head']}{MASK}", out)
