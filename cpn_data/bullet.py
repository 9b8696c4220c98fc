"""pybullet, imported without the build-time line it prints on stderr.

pybullet's C module prints ``pybullet build time: ...`` on file descriptor 2
when it is first imported; a command that fails on a bad option would show it
before its one error line. Modules import pybullet from here.
"""
from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def quiet_fd(fd: int):
    """Send what C code writes to file descriptor ``fd`` (1: stdout, 2: stderr) to /dev/null inside the block."""
    (sys.stdout if fd == 1 else sys.stderr).flush()
    saved = os.dup(fd)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)


with quiet_fd(2):
    import pybullet  # noqa: E402
