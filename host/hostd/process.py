"""Process-level rules for hostd: children that must not outlive it (the embedded broker,
rig-sim) and one hostd per data dir.

Only the pre-exec hook and the data dir's lock live here; each launcher keeps its own start/stop
logic.
"""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import time
from pathlib import Path

from hostd.errors import HostdError


def _load_prctl():
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


# Looked up once in the parent: the child between fork and exec must not import or allocate
# much (another thread may hold a lock that the child would then wait on forever).
_PRCTL = _load_prctl()
_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = int(signal.SIGKILL), niceness: int = 0):
    """A `preexec_fn` that makes the child get `sig` when its parent dies, even by kill -9,
    and (``niceness`` > 0) run at a lower CPU priority.

    Linux sends it when the *thread* that started the child exits, so start such children
    from a thread that lives as long as the process (hostd's main thread).
    """

    def hook() -> None:
        if _PRCTL is not None:
            _PRCTL(_PR_SET_PDEATHSIG, sig)
        if niceness:
            os.nice(niceness)

    return hook


LOCK_FILE = "hostd.lock"  # in the data dir: flock'd by the hostd that owns it, holds its pid


class DataDirLock:
    """One hostd per data dir: an exclusive `flock` on <data-dir>/hostd.lock, held as long as
    the process lives. Two hostds started in the same instant cannot both get it (a pid file
    read and then written can), and the kernel drops it when its holder dies, by kill -9 too,
    so a restart after a crash is never refused. The descriptor is not inherited: a broker or
    rig-sim left behind by a killed hostd holds nothing."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "DataDirLock":
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise HostdError(f"cannot open {self.path} to lock data dir {self.data_dir}: "
                             f"{exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise HostdError(f"cannot lock data dir {self.data_dir} ({self.path}): "
                                 f"{exc.strerror}") from None
            holder = self._holder()
            raise HostdError(f"another hostd ({f'pid {holder}' if holder else 'pid unknown'}) "
                             f"holds data dir {self.data_dir}; stop it first or use another "
                             "--data-dir") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def _holder(self) -> int | None:
        """The holder's pid from the file. It writes it just after taking the lock, so a
        loser of a race that reads an empty file tries again for a moment."""
        for _ in range(20):
            try:
                text = self.path.read_text().strip()
            except OSError:
                return None
            if text.isdigit():
                return int(text)
            time.sleep(0.025)
        return None

    def release(self) -> None:
        """Only at the very end of a clean exit (the file stays: unlinking it would let a
        hostd that opened it before the unlink lock a file nobody else can see)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
