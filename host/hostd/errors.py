"""The one exception type hostd raises at its boundary.

Every error a user can see is a HostdError (or a subclass) whose message says what was wrong
and what to do; the CLI prints it on one line, the service logs it and reports it on MQTT.
"""

from __future__ import annotations

import errno
import sqlite3


class HostdError(Exception):
    """An error with a message a user can act on."""


def shown(value: object, limit: int = 40) -> str:
    """`value` as an error message quotes it: its repr, cut to `limit` characters, so a huge
    value from a request is never echoed back whole."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def disk_full(exc: BaseException) -> str | None:
    """What to tell the user when `exc` (or what caused it) is a full disk, else None."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            where = f" writing {exc.filename}" if exc.filename else ""
            return f"disk full{where} ({exc.strerror}); free some space, then resume the job"
        if isinstance(exc, sqlite3.OperationalError) and "disk is full" in str(exc):
            return f"disk full writing the job store ({exc}); free some space, then resume the job"
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None
