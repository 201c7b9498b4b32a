"""Orbax checkpoints of the whole training state (params, optimisers, replay, env state, keys).

Layout: RUN/checkpoints/<chunk>/{state, meta}; `meta` is JSON with the resolved config and the
counters. Orbax writes each checkpoint into a temporary folder and renames it when complete, so
a process killed mid-save leaves at worst a temporary folder that `latest` ignores: the newest
*finished* checkpoint always loads. Saves are synchronous because the training loop donates
the state's buffers to the next chunk.

The state is stored as a flat dict of its non-empty leaves (orbax refuses zero-size arrays,
which mjx.Data has), keyed by leaf index, with the leaves' key paths, shapes and dtypes in
`meta["leaves"]`; restore checks them against the state this code builds and rebuilds the
empty leaves. An agent's params are saved once more as item `params` so that evaluation can
load them without the replay.

Silent corruption is caught: after a save, the SHA-256 of every file of the checkpoint goes
into RUN/checkpoints/<chunk>/gtrl-checksums.json, and a restore first re-hashes the files it
reads (the item's and the metadata's): a changed byte gives the same clear "corrupt" error as a
truncated file, naming the next older checkpoint to fall back to.

The checksum file seals a checkpoint: one without it (a process killed between orbax's commit
and the checksum write, or the file removed) cannot be verified and is not used. Loading the
newest checkpoint then falls back to the newest sealed one, saying so; a run that resumes moves
the unsealed folders to RUN/untrusted-checkpoints/ (kept, never deleted) so that its own saves
of those chunks do not collide with them.

Every failure to load (missing, corrupt, written by a different config or code) raises one
GTRLError that says what to do.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import logging
import os
import pathlib
import re
import shutil
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp

from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError
from train.distributed import is_peer_loss

CHECKSUMS = "gtrl-checksums.json"


class NoCheckpoint(GTRLError):
    """A run folder without a finished checkpoint (the run stopped before its first save)."""


def _step_folders(run_dir) -> list[pathlib.Path]:
    """Committed orbax step folders (plain numbers; unfinished saves are temporary folders)."""
    folder = pathlib.Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()]


def finished_checkpoints(run_dir) -> list[int]:
    """Chunk numbers of the finished (committed and sealed by their checksum file) checkpoints
    of a run folder, oldest first, without opening orbax."""
    return sorted(int(p.name) for p in _step_folders(run_dir) if (p / CHECKSUMS).is_file())


def unsealed_checkpoints(run_dir) -> list[int]:
    """Chunk numbers of committed checkpoints without their checksum file (not trusted)."""
    return sorted(int(p.name) for p in _step_folders(run_dir) if not (p / CHECKSUMS).is_file())


def recovery_hint(run_dir) -> str:
    """What to do after a failure in `run_dir`: resume from its newest finished checkpoint, or,
    when it has none, start afresh in it (which `gtrl train` accepts for such a folder)."""
    done = finished_checkpoints(run_dir)
    if done:
        return (f"checkpoint {done[-1]} is intact: continue with `gtrl train --out {run_dir} "
                f"--resume`")
    return (f"no checkpoint was saved yet: run the same `gtrl train` command again (without "
            f"--resume) to start afresh in {run_dir}")


def _require_space(directory: pathlib.Path, nbytes: int) -> None:
    """OSError(ENOSPC) unless the disk holding `directory` has room for ~nbytes more."""
    folder = directory
    while not folder.exists():
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    need = int(nbytes * 1.05) + (4 << 20)      # arrays + orbax/tensorstore bookkeeping
    if free < need:
        raise OSError(errno.ENOSPC, f"no space left for a checkpoint of {need / 1e6:.0f} MB on "
                                    f"{folder} ({free / 1e6:.0f} MB free): free some space; "
                                    f"{recovery_hint(directory.parent)}")


class _quiet_worker_errors:
    """Capture what orbax's worker threads print to stderr (tracebacks, absl ERROR lines, and
    asyncio's "exception was never retrieved" for each failed write) while a save runs: the
    failure is reported once, by `_save_error`. Those loggers' records go to a handler of
    their own: the root logger's handler (logging.basicConfig, set up by a dependency) holds
    the real stderr, which redirecting sys.stderr does not reach."""

    LOGGERS = ("absl", "asyncio")

    def __enter__(self):
        self._buffer = io.StringIO()
        self._redirect = contextlib.redirect_stderr(self._buffer)
        self._redirect.__enter__()
        self._handler = logging.StreamHandler(self._buffer)
        self._loggers = [logging.getLogger(name) for name in self.LOGGERS]
        self._propagate = [logger.propagate for logger in self._loggers]
        for logger in self._loggers:
            logger.addHandler(self._handler)
            logger.propagate = False
        return self._buffer

    def __exit__(self, *exc):
        if exc[0] is None:
            for logger, propagate in zip(self._loggers, self._propagate):
                logger.removeHandler(self._handler)
                logger.propagate = propagate
        # else: after a failed save orbax's threads may still log it (when the manager closes,
        # at exit, when its futures are collected), with tracebacks: the loggers stay
        # captured, the failure is reported once already
        self._redirect.__exit__(*exc)


def _remove_partial(directory: pathlib.Path, chunk: int) -> None:
    for path in directory.glob(f"{chunk}.orbax-checkpoint-tmp*"):
        shutil.rmtree(path, ignore_errors=True)


def _save_error(where: pathlib.Path, error: Exception, noise: str) -> OSError:
    """One OSError for a failed save: the errno when the storage layer reported one."""
    text = f"{error} {noise}"
    code = re.search(r"os_error_code='(\d+)'|\[Errno (\d+)\]", text)
    number = int(next(g for g in code.groups() if g)) if code else errno.EIO
    reason = os.strerror(number) if code else f"{type(error).__name__}: {str(error)[:200]}"
    return OSError(number, f"saving checkpoint {where} failed ({reason}); nothing of it was "
                           f"kept; {recovery_hint(where.parent.parent)}")


def _digest(path: pathlib.Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_checksums(step_dir: pathlib.Path) -> None:
    """SHA-256 of every file below a finished checkpoint folder, into CHECKSUMS (atomic)."""
    sums = {str(p.relative_to(step_dir)): _digest(p) for p in sorted(step_dir.rglob("*"))
            if p.is_file() and p.name != CHECKSUMS}
    write_atomic(step_dir / CHECKSUMS, lambda f: f.write(json.dumps(sums, indent=0).encode()))


def verify_checksums(step_dir: pathlib.Path, items: tuple[str, ...]) -> str | None:
    """None if every recorded file below `items` (sub-folders of the checkpoint) still has its
    checksum, else what differs (a missing checksum file too: the checkpoint is unsealed)."""
    path = step_dir / CHECKSUMS
    if not path.is_file():
        return f"it has no {CHECKSUMS} (unsealed)"
    try:
        sums = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        return f"unreadable {CHECKSUMS} ({e})"
    for name, digest in sums.items():
        if name.split("/")[0] not in items:
            continue
        file = step_dir / name
        if not file.is_file():
            return f"{name} is missing"
        if _digest(file) != digest:
            return f"{name} changed since it was saved (checksum mismatch)"
    return None


# Config fields that may differ between a checkpoint and the run that resumes it.
RESUMABLE_CHANGES = ("total_steps", "checkpoint_every", "keep_checkpoints", "progress",
                     "eval_every", "eval_seeds", "eval_episodes", "stop_at_success")


def _manager(directory: pathlib.Path, keep: int | None, read_only: bool = False):
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=not read_only, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory.absolute(), options=options,
                                 item_names=("state", "params", "meta"))


def leaf_table(tree) -> list[dict]:
    """Key path, shape and dtype of every leaf, in flattening order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [{"path": jax.tree_util.keystr(path), "shape": list(leaf.shape),
             "dtype": str(np.dtype(leaf.dtype))} for path, leaf in flat]


def _flat_nonempty(tree) -> dict:
    leaves = jax.tree_util.tree_leaves(tree)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves) if leaf.size > 0}


class Checkpoints:
    """The checkpoints of one run folder: save, find the newest, restore."""

    def __init__(self, run_dir: str | os.PathLike, keep: int = 3, read_only: bool = False):
        self.directory = pathlib.Path(run_dir) / "checkpoints"
        self._warned: set[int] = set()
        if read_only and not self.directory.is_dir():
            if (pathlib.Path(run_dir) / "config.json").is_file():
                raise NoCheckpoint(f"{run_dir} has no finished checkpoint: its run stopped "
                                   f"before the first one was saved")
            raise GTRLError(f"{run_dir} has no checkpoints/ folder: is it a run folder written "
                            f"by `gtrl train`?")
        if not read_only and jax.process_index() == 0:     # one process moves them
            set_aside_unsealed(run_dir)
        self._mngr = _manager(self.directory, None if read_only else keep, read_only)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def steps(self) -> list[int]:
        """Chunk numbers of the finished (sealed) checkpoints, oldest first."""
        return [s for s in sorted(self._mngr.all_steps())
                if (self.directory / str(s) / CHECKSUMS).is_file()]

    def latest(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, chunk: int, state, meta: dict, params=None) -> None:
        """Save `state` (any pytree of arrays) as checkpoint `chunk`, plus `params` if given.

        A disk too small for it is found before orbax writes anything (OSError ENOSPC, one
        line); any other failure of the save (the checksum file's too) leaves no partial folder
        and raises one OSError, with orbax's worker-thread tracebacks kept off the terminal;
        its message says how to go on (checkpoint.recovery_hint)."""
        nbytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves((state, params)))
        _require_space(self.directory, nbytes)
        meta = {**meta, "leaves": leaf_table(state)}
        items = {"state": ocp.args.StandardSave(_flat_nonempty(state)),
                 "meta": ocp.args.JsonSave(meta)}
        if params is not None:
            items["params"] = ocp.args.StandardSave(params)
        with _quiet_worker_errors() as noise:
            try:
                self._mngr.save(chunk, args=ocp.args.Composite(**items), force=True)
                self._mngr.wait_until_finished()
            except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one
                _remove_partial(self.directory, chunk)
                if is_peer_loss(e):   # a lost process, not a bad save: the supervisor says so
                    raise
                raise _save_error(self.directory / str(chunk), e, noise.getvalue()) from None
        if jax.process_index() == 0:     # once, after every process's shards are in
            try:
                write_checksums(self.directory / str(chunk))
            except OSError as e:    # an unsealed checkpoint would not be used: do not leave one
                shutil.rmtree(self.directory / str(chunk), ignore_errors=True)
                raise _save_error(self.directory / str(chunk), e, "") from None

    def _verify(self, chunk: int, items: tuple[str, ...]) -> None:
        problem = verify_checksums(self.directory / str(chunk), items + ("meta",))
        if problem:
            older = [s for s in self.steps() if s < chunk]
            fallback = (f"delete that folder to resume from checkpoint {older[-1]}, the next "
                        f"older one" if older else "no older checkpoint is left: start a new "
                        "run folder")
            raise GTRLError(f"checkpoint {self.directory / str(chunk)} is corrupt: {problem}; "
                            f"{fallback}")

    def read_meta(self, chunk: int | None = None) -> dict:
        """The JSON metadata of a checkpoint (default: the newest)."""
        chunk = self._pick(chunk)
        try:
            return self._mngr.restore(chunk, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one
            if is_peer_loss(e):   # a lost process, not a bad checkpoint: keep it
                raise
            raise GTRLError(f"checkpoint {self.directory / str(chunk)} has unreadable metadata "
                            f"({type(e).__name__}: {e}); delete that folder to fall back to "
                            f"an older checkpoint") from None

    def restore(self, abstract_state, chunk: int | None = None):
        """(state, meta) of a checkpoint; `abstract_state` gives structure, shapes, dtypes and
        shardings (jax.ShapeDtypeStruct leaves, e.g. from jax.eval_shape)."""
        chunk = self._pick(chunk)
        self._verify(chunk, ("state",))
        meta = self.read_meta(chunk)
        where = self.directory / str(chunk)
        want = leaf_table(abstract_state)
        have = meta.get("leaves")
        if have != want:
            diff = _first_difference(have or [], want)
            raise GTRLError(f"checkpoint {where} holds a different training state than this "
                            f"run builds ({diff}); it was written by another config or version "
                            f"of gtrl: start a new run folder")
        leaves, treedef = jax.tree_util.tree_flatten(abstract_state)
        target = {f"{i:05d}": leaf for i, leaf in enumerate(leaves) if _size(leaf.shape) > 0}
        try:
            out = self._mngr.restore(chunk, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target)))
            flat = out["state"]
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one
            if is_peer_loss(e):   # a lost process, not a bad checkpoint: keep it
                raise
            raise GTRLError(f"checkpoint {where} is corrupt or incomplete ({type(e).__name__}: "
                            f"{str(e).splitlines()[0][:300] if str(e) else ''}); delete that "
                            f"folder to resume from an older one, or start a new run "
                            f"folder") from None
        restored = []
        for i, leaf in enumerate(leaves):
            name = f"{i:05d}"
            if name in target:
                value = flat[name]
                if tuple(value.shape) != tuple(leaf.shape) or value.dtype != leaf.dtype:
                    raise GTRLError(f"checkpoint {where}: array {want[i]['path']} is "
                                    f"{value.dtype}{tuple(value.shape)}, expected "
                                    f"{leaf.dtype}{tuple(leaf.shape)}; start a new run folder")
                restored.append(value)
            else:
                restored.append(jax.device_put(np.zeros(leaf.shape, leaf.dtype), leaf.sharding)
                                if getattr(leaf, "sharding", None) is not None
                                else np.zeros(leaf.shape, leaf.dtype))
        return jax.tree_util.tree_unflatten(treedef, restored), meta

    def restore_params(self, chunk: int | None = None):
        """The `params` item (numpy arrays, leading seed axis) and meta of a checkpoint."""
        chunk = self._pick(chunk)
        self._verify(chunk, ("params",))
        meta = self.read_meta(chunk)
        try:
            params = self._mngr.restore(chunk, args=ocp.args.Composite(
                params=ocp.args.StandardRestore()))["params"]
        except Exception as e:  # noqa: BLE001
            if is_peer_loss(e):   # a lost process, not a bad checkpoint: keep it
                raise
            raise GTRLError(f"checkpoint {self.directory / str(chunk)} has no readable params "
                            f"({type(e).__name__}); delete it or use an older one") from None
        return params, meta

    def _pick(self, chunk):
        steps = self.steps()
        unsealed = [s for s in sorted(self._mngr.all_steps()) if s not in steps]
        if chunk in unsealed:
            raise GTRLError(f"checkpoint {self.directory / str(chunk)} {_UNSEALED}; "
                            + (f"use checkpoint {steps[-1]}" if steps else
                               "no sealed checkpoint is left"))
        if not steps:
            if unsealed:
                raise NoCheckpoint(f"{self.directory.parent} has no finished checkpoint: "
                                   f"checkpoint {unsealed[-1]} {_UNSEALED}; "
                                   f"{recovery_hint(self.directory.parent)}")
            raise NoCheckpoint(f"{self.directory.parent} has no finished checkpoint: its run "
                               f"stopped before the first one was saved")
        if chunk is None:
            newer = [s for s in unsealed if s > steps[-1]]
            if newer and newer[-1] not in self._warned:
                self._warned.add(newer[-1])
                print(f"gtrl: warning: checkpoint {self.directory / str(newer[-1])} "
                      f"{_UNSEALED}; using checkpoint {steps[-1]}, the newest sealed one",
                      file=sys.stderr)
            return steps[-1]
        if chunk not in steps:
            raise GTRLError(f"no checkpoint {chunk} in {self.directory}; have {steps}")
        return chunk

    def close(self):
        self._mngr.close()


_UNSEALED = (f"has no {CHECKSUMS} (its save was cut off before the checksums were written, "
             f"or the file was removed): it cannot be verified and is not used")


def set_aside_unsealed(run_dir) -> list[pathlib.Path]:
    """Move the unsealed checkpoints of a run folder to RUN/untrusted-checkpoints/<chunk> (a
    resumed run saves those chunks anew); returns where they went."""
    moved = []
    for chunk in unsealed_checkpoints(run_dir):
        source = pathlib.Path(run_dir) / "checkpoints" / str(chunk)
        aside = pathlib.Path(run_dir) / "untrusted-checkpoints"
        target, n = aside / str(chunk), 1
        while target.exists():          # an earlier one of the same chunk stays too
            target, n = aside / f"{chunk}.{n}", n + 1
        aside.mkdir(exist_ok=True)
        shutil.move(source, target)
        print(f"gtrl: warning: checkpoint {source} {_UNSEALED}: moved it to {target}",
              file=sys.stderr)
        moved.append(target)
    return moved


def config_mismatch(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted names of config fields that differ (ignoring RESUMABLE_CHANGES at top level)."""
    diffs = []
    for name in sorted(set(saved) | set(current)):
        if not prefix and name in RESUMABLE_CHANGES:
            continue
        a, b = saved.get(name, "<missing>"), current.get(name, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += config_mismatch(a, b, prefix + name + ".")
        elif _norm(a) != _norm(b):
            diffs.append(f"{prefix}{name}: checkpoint {a!r} vs now {b!r}")
    return diffs


def _size(shape) -> int:
    return int(np.prod(shape)) if len(shape) else 1


def _first_difference(have: list, want: list) -> str:
    if len(have) != len(want):
        return f"{len(have)} arrays saved, {len(want)} expected"
    for h, w in zip(have, want):
        if h != w:
            return f"saved {h['path']} {h['dtype']}{h['shape']} vs now {w['path']} {w['dtype']}{w['shape']}"
    return "no difference"


def _norm(value):
    if isinstance(value, (list, tuple)):
        return [_norm(v) for v in value]
    return value
