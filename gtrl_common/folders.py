"""Checks of an output folder a command is about to create and fill."""
from __future__ import annotations

import pathlib

from gtrl_common.errors import GTRLError


def check_new_folder(path, what: str) -> pathlib.Path:
    """GTRLError unless `path` is absent or an empty folder (`what` names it in the message:
    "--out runs/x"). A file there, even an empty one, is not a folder and is said to be one."""
    path = pathlib.Path(path)
    if path.is_dir():
        if any(path.iterdir()):
            raise GTRLError(f"{what} already exists and is not empty; choose a new folder")
    elif path.exists() or path.is_symlink():
        kind = "an empty file" if path.is_file() and path.stat().st_size == 0 else "a file"
        raise GTRLError(f"{what} is {kind}, not a folder; choose a folder name (or delete it)")
    return path
