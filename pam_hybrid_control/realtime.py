"""Keeping a node's memory resident (``mlockall``), as real-time robot software does.

A page of code or data that the kernel has reclaimed (memory pressure, or a proactive
reclaimer such as DAMON's pageout on this kind of virtual machine) is read back from disk
the next time it is touched: the process pauses for that long. For the plant's 250 Hz loop
that pause is a lost deadline. Locking every current and future page keeps them resident.
It needs ``CAP_IPC_LOCK`` or a large enough ``RLIMIT_MEMLOCK`` (``ulimit -l``; set in
``/etc/security/limits.conf`` for real-time users); without either it fails and the node
runs unlocked.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

MCL_CURRENT = 1
MCL_FUTURE = 2


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux; elsewhere
    nothing)."""
    libc = _libc()
    if libc is not None:
        libc.prctl(PR_SET_PDEATHSIG, sig)


def lock_memory() -> str:
    """Lock every page of this process, now and in future, into RAM; "" on success, else
    why not (the process goes on unlocked)."""
    libc = _libc()
    if libc is None:
        return f"mlockall is not available on {sys.platform}"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        return (f"mlockall failed: {os.strerror(errno)} (needs CAP_IPC_LOCK or a larger "
                f"RLIMIT_MEMLOCK: ulimit -l)")
    return ""


def unlock_memory() -> str:
    """Undo :func:`lock_memory`; "" on success, else why not."""
    libc = _libc()
    if libc is None:
        return f"munlockall is not available on {sys.platform}"
    if libc.munlockall() != 0:
        return f"munlockall failed: {os.strerror(ctypes.get_errno())}"
    return ""


def locked_kb() -> int | None:
    """This process's locked memory [kB] (``VmLck``), or None where unknown."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None
