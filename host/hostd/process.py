"""Child processes that must not outlive hostd (the embedded broker, rig-sim).

Only the pre-exec hook lives here; each launcher keeps its own start/stop logic.
"""

from __future__ import annotations

import os
import signal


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
