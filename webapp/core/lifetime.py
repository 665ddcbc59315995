"""A child process that ends with its parent, however the parent ends.

`sopra serve` starts `sopra bridge sim` as a child. If the server is killed (kill -9, OOM),
an orphaned simulator would keep publishing mocap under the robot's keys, and a restarted
server would start a second one beside it: two plants answering one controller. Linux's
PR_SET_PDEATHSIG sends the child a signal when its parent dies. The simulator asks for
SIGKILL: with a handler (SIGTERM) it stayed alive whenever the server died while the
simulator's main thread was in a blocking native call, and an orphaned plant has nothing to
serve or vent.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
"""prctl option (linux/prctl.h)."""


def end_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> bool:
    """Ask for `sig` when the parent dies; False if `parent_pid` is not (any more) our parent.

    Raises OSError where the OS has no PR_SET_PDEATHSIG (not Linux).
    """
    if not sys.platform.startswith("linux"):
        raise OSError("ending with the parent process needs Linux (PR_SET_PDEATHSIG)")
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    # Set after the fork: if the parent died in between, we are already someone else's child.
    return os.getppid() == parent_pid
