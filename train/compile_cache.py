"""JAX's persistent compilation cache for every `gtrl` command.

A training chunk takes 30-40 s to compile on a GPU (about as long on a CPU); a resumed run, an
evaluation after training, a re-run study stage or a second process with the same program
then loads it from disk in a second or two. The cache lives in $GTRL_COMPILE_CACHE (default
~/.cache/gtrl-jax/xla); GTRL_COMPILE_CACHE=off turns it off. Programs that compile in under
a second are not stored.
"""
from __future__ import annotations

import json
import os
import pathlib
import warnings

import jax

from gtrl_common.atomic import write_atomic


def cache_dir() -> pathlib.Path | None:
    """The cache folder, or None when switched off."""
    value = os.environ.get("GTRL_COMPILE_CACHE", "")
    if value.lower() in ("off", "0", "none", "false"):
        return None
    return pathlib.Path(value) if value else pathlib.Path.home() / ".cache" / "gtrl-jax" / "xla"


def enable() -> pathlib.Path | None:
    """Point jax at the cache folder (before the first compilation); returns it."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:                     # a read-only home: compile as before, uncached
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # A cache entry that cannot be written (full disk, `ulimit -f`) or read back (a truncated
    # one) only costs a compile: not worth a warning on every run's terminal.
    warnings.filterwarnings("ignore", message="Error (writing|reading) persistent compilation "
                                              "cache entry")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return folder


# The first chunk's wall time (compile + run) per program, for the "compiling ... (≈ N s)" line
# of the next run with the same program: a small JSON file next to the cache.
FIRST_CHUNK_TIMES = "gtrl-first-chunk-seconds.json"


def _times_file() -> pathlib.Path | None:
    folder = cache_dir()
    return None if folder is None else folder / FIRST_CHUNK_TIMES


def _read_times() -> dict:
    path = _times_file()
    try:
        times = json.loads(path.read_text()) if path is not None else {}
    except (OSError, ValueError):       # missing or damaged: no estimate, nothing worse
        return {}
    return times if isinstance(times, dict) else {}


def first_chunk_estimate(program: str) -> float | None:
    """Seconds the first chunk of `program` (a key, e.g. loop.program_key + the backend) took
    last time, or None."""
    value = _read_times().get(program)
    return float(value) if isinstance(value, (int, float)) and value > 0 else None


def record_first_chunk(program: str, seconds: float) -> None:
    """Remember the first chunk's seconds for the next run of `program` (best effort)."""
    path = _times_file()
    if path is None:
        return
    times = _read_times()
    times[program] = round(float(seconds), 1)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, lambda f: f.write(json.dumps(times, indent=0).encode()))
    except OSError:                     # a full or read-only disk: only the estimate is lost
        pass
