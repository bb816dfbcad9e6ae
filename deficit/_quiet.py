"""Silence the C-level stdout chatter of pybullet (build time, URDF warnings) so that machine-readable
output (--json) stays parseable."""
from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def quiet_c_stdout():
    """Redirect file descriptor 1 (and 2) to /dev/null for the duration of the block."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        fds = [os.dup(1), os.dup(2)]
    except (OSError, ValueError):  # no real fds (e.g. some test runners)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(fds[0], 1)
        os.dup2(fds[1], 2)
        for fd in fds + [devnull]:
            os.close(fd)


def import_pybullet():
    with quiet_c_stdout():
        import pybullet  # noqa: F401  (prints its build time on import)
    return pybullet
