"""Process-tree hygiene: a child must not outlive the process that supervises it."""

from __future__ import annotations

import ctypes
import signal

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """preexec_fn for Popen: the kernel sends SIGKILL to this child when its parent dies (Linux), so a
    SIGKILLed worker or server never leaves a job running unsupervised."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass
