"""Masking secrets in any text the project writes: logs, records, saved configs, error lines.

Light on purpose (no MLflow or torch import), so the command line can redact Hydra's own error
line before anything heavy loads.
"""

from __future__ import annotations

import logging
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


def redact_record(record: logging.LogRecord) -> logging.LogRecord:
    """``record`` with its message, traceback and stack text redacted (formatted once, here)."""
    try:
        message = record.getMessage()
    except (TypeError, ValueError):  # a malformed format: leave it to logging's own error report
        return record
    record.msg, record.args = redact(message), None
    if record.exc_info and not record.exc_text:
        record.exc_text = logging.Formatter().formatException(record.exc_info)
    if record.exc_text:
        record.exc_text = redact(record.exc_text)
    if record.stack_info:
        record.stack_info = redact(record.stack_info)
    return record


class RedactFilter(logging.Filter):
    """A handler filter that masks passwords in every record it passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        redact_record(record)
        return True


_FILTER = RedactFilter()
_installed_factory = None


def install_log_filter() -> None:
    """Mask passwords in every log record of this process, from any logger to any handler.

    Records are redacted where they are made (the record factory), so handlers added later
    (Hydra's file log, a library's own) never see the plain text; the root logger's current
    handlers also get ``RedactFilter``, for records rebuilt elsewhere (``logging.makeLogRecord``
    of a worker's record). Call it first thing on the command line; calling it again is harmless.
    """
    global _installed_factory
    current = logging.getLogRecordFactory()
    if current is not _installed_factory:
        def factory(*args, **kwargs):
            return redact_record(current(*args, **kwargs))

        _installed_factory = factory
        logging.setLogRecordFactory(factory)
    for handler in logging.getLogger().handlers:
        if _FILTER not in handler.filters:
            handler.addFilter(_FILTER)
