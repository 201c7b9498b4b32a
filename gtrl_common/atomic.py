"""Writing a file so that a crash or a failure never leaves half of it.

A regular file (or a new one) is written to a temporary file beside it, flushed to disk and
renamed over it. A symbolic link is followed: its target is what gets written, the link stays.
A target that is not a regular file (a terminal, a pipe, /dev/stdout, /proc/self/fd/1) cannot
be replaced by a rename, so it is written to directly.
"""
from __future__ import annotations

import os
import stat
import tempfile

from gtrl_common.errors import GTRLError


def umask_mode() -> int:
    """The mode a plain `open(path, 'w')` would give a new file (0o666 minus the umask):
    mkstemp's 0o600 would hide a file from a service running as another user."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path, write, suffix: str = "") -> None:
    """Call `write(file)` (a binary file object) to fill `path`: atomically for a regular or
    new file, through a link to its target, directly into a non-regular file."""
    path = os.path.realpath(os.fspath(path))     # a link: write its target, keep the link
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        mode = None
    if mode is not None and stat.S_ISDIR(mode):
        raise GTRLError(f"{path!r} is a folder; name a file to write")
    if mode is not None and not stat.S_ISREG(mode):   # a device, pipe or terminal
        with open(path, "wb") as f:
            write(f)
        return
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise GTRLError(f"output folder {folder!r} does not exist; create it first")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


__all__ = ["umask_mode", "write_atomic"]
