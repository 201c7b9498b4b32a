"""`mujoco.mjx`, imported without the noise of its optional-backend probe.

Importing mujoco.mjx imports its Warp backend module, which tries `import warp` and prints
"Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout when the
optional Warp package is absent (the usual case) — into the middle of every command's output.
This module imports mjx once with stdout captured, drops exactly those two probe lines and
re-prints anything else; a real import failure of mjx itself still raises.
"""
from __future__ import annotations

import contextlib
import io
import sys

_PROBE_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _quiet_import():
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx as module  # quiet: mjx's probe messages filtered
    for line in captured.getvalue().splitlines():
        if not line.startswith(_PROBE_LINES):
            print(line, file=sys.stdout)
    return module


mjx = _quiet_import()

__all__ = ["mjx"]
