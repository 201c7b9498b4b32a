"""JAX's persistent compilation cache for every `gtrl` command.

A training chunk takes 30-40 s to compile on a GPU (about as long on a CPU); a resumed run, an
evaluation after training, a re-run study stage or a second process with the same program
then loads it from disk in a second or two. The cache lives in $GTRL_COMPILE_CACHE (default
~/.cache/gtrl-jax/xla); GTRL_COMPILE_CACHE=off turns it off. Programs that compile in under
a second are not stored.
"""
from __future__ import annotations

import os
import pathlib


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
    import jax
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:                     # a read-only home: compile as before, uncached
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return folder
