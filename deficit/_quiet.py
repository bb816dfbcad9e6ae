"""Silence the C-level stdout chatter of pybullet (build time, URDF warnings) and OpenSim (model
summaries) so that machine-readable output (--json) stays parseable."""
from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def quiet_c_stdout(log: str | os.PathLike | None = None):
    """Redirect file descriptors 1 and 2 to /dev/null (or append them to the file `log`) for the
    duration of the block."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        fds = [os.dup(1), os.dup(2)]
    except (OSError, ValueError):  # no real fds (e.g. some test runners)
        yield
        return
    sink = os.open(os.devnull if log is None else os.fspath(log), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(sink, 1)
        os.dup2(sink, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(fds[0], 1)
        os.dup2(fds[1], 2)
        for fd in fds + [sink]:
            os.close(fd)


def import_pybullet():
    with quiet_c_stdout():
        import pybullet  # noqa: F401  (prints its build time on import)
    return pybullet
