"""Demonstration datasets: collected by the privileged expert (`collect`), stored one frame per
step with stacks rebuilt on read (as gtrl_jax/replay.py).

A dataset is a folder:
    manifest.json      format, world, seed, episodes, steps, env config, expert config, ...
    frames.npy         uint8 (N, H, W, C): the NEWEST frame of step n's observation
    goal.npy           float32 (N, 2): the goal state (d_hat, dphi_hat) of that same observation
    action.npy         float32 (N, 2): the expert's clean normalised action at that observation
    episode_start.npy  int64 (E + 1,): step n belongs to episode e iff start[e] <= n < start[e+1]

Storing frames once (not K-frame stacks) cuts the paper-sized set (17 k steps at 160x120 RGB,
K = 4) from 4 GB to 1 GB. `stack_indices` rebuilds the observation's stack from the K newest
frames, clamped at the episode's first frame — exactly the env's reset rule (first frame
repeated; both through gtrl_jax/runtime/frame_stack.py). Every file is written to a temp name
and renamed; the manifest goes last, so a folder with a manifest is complete.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import numpy as np

from envs.expert import rollout
from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError
from gtrl_common.folders import check_new_folder
from gtrl_jax.runtime import frame_stack

FORMAT = "gtrl-demos"
FORMAT_VERSION = 1
ARRAYS = ("frames", "goal", "action", "episode_start")


@dataclasses.dataclass(frozen=True)
class Demos:
    """An in-memory dataset (see the module docstring for the fields)."""
    frames: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    episode_start: np.ndarray
    manifest: dict

    @property
    def steps(self) -> int:
        return int(self.frames.shape[0])

    @property
    def episodes(self) -> int:
        return int(self.episode_start.shape[0] - 1)

    def first_step(self) -> np.ndarray:
        """(N,) index of the first step of each step's episode."""
        lengths = np.diff(self.episode_start)
        return np.repeat(self.episode_start[:-1], lengths)

    def stack_indices(self, frames: int) -> np.ndarray:
        """(N, frames) frame indices of each step's stack, oldest first, clamped at episode start."""
        first = self.first_step()
        return first[:, None] + frame_stack.history(np.arange(self.steps) - first, frames, np)

    def stacks(self, idx, frames: int) -> np.ndarray:
        """uint8 (len(idx), H, W, C*frames) image stacks of steps idx (newest frame last)."""
        sel = self.stack_indices(frames)[np.asarray(idx)]
        return frame_stack.from_frames(self.frames[sel], np)   # frames (B, K, H, W, C)


def _atomic_save(folder: pathlib.Path, name: str, write) -> None:
    write_atomic(folder / name, write)


def validate(frames, goal, action, episode_start) -> None:
    """GTRLError unless the arrays form a consistent, non-empty dataset."""
    n = frames.shape[0] if frames.ndim == 4 else -1
    if frames.ndim != 4 or frames.dtype != np.uint8:
        raise GTRLError(f"demo frames must be uint8 (N, H, W, C), got {frames.dtype} {frames.shape}")
    if n == 0:
        raise GTRLError("the demonstration dataset is empty (0 steps); collect some episodes "
                        "with `gtrl collect`")
    for name, a in (("goal", goal), ("action", action)):
        if a.ndim != 2 or a.shape[0] != n or not np.all(np.isfinite(a)):
            raise GTRLError(f"demo {name} must be finite (N={n}, D), got shape {a.shape}")
    if np.any(np.abs(action) > 1.0 + 1e-6):
        raise GTRLError("demo actions must be normalised to [-1, 1]")
    s = episode_start
    if (s.ndim != 1 or s.shape[0] < 2 or s[0] != 0 or s[-1] != n or np.any(np.diff(s) <= 0)):
        raise GTRLError(f"demo episode_start must rise strictly from 0 to N={n}, got {s[:5]}...")


def save(folder, frames, goal, action, episode_start, manifest: dict) -> pathlib.Path:
    """Write a dataset into `folder` (created; must be empty or absent). Returns the folder."""
    folder = pathlib.Path(folder)
    frames, goal = np.asarray(frames), np.asarray(goal, np.float32)
    action, episode_start = np.asarray(action, np.float32), np.asarray(episode_start, np.int64)
    validate(frames, goal, action, episode_start)
    check_new_folder(folder, str(folder))
    folder.mkdir(parents=True, exist_ok=True)
    for name, arr in zip(ARRAYS, (frames, goal, action, episode_start)):
        _atomic_save(folder, f"{name}.npy", lambda f, a=arr: np.save(f, a, allow_pickle=False))
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **manifest,
            "steps": int(frames.shape[0]), "episodes": int(episode_start.shape[0] - 1),
            "image_shape": list(frames.shape[1:])}
    _atomic_save(folder, "manifest.json", lambda f: f.write(json.dumps(meta, indent=1).encode()))
    return folder


def load(folder, mmap: bool = False) -> Demos:
    """Read and check a dataset folder written by `save` (GTRLError says what is wrong)."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise GTRLError(f"{folder} is not a folder; collect a dataset into it first (gtrl collect)")
    mpath = folder / "manifest.json"
    if not mpath.is_file():
        raise GTRLError(f"{folder} has no manifest.json: not a (complete) dataset "
                        f"written by `gtrl collect`")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise GTRLError(f"{folder}: manifest.json is corrupt ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise GTRLError(f"{folder}: manifest.json is not a {FORMAT!r} manifest")
    arrays = {}
    for name in ARRAYS:
        path = folder / f"{name}.npy"
        try:
            arrays[name] = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise GTRLError(f"{folder}: cannot read {name}.npy ({type(e).__name__}: {e}); "
                            f"the dataset is incomplete or corrupt, collect it again") from None
    validate(arrays["frames"], arrays["goal"], arrays["action"], arrays["episode_start"])
    if manifest.get("steps") != arrays["frames"].shape[0]:
        raise GTRLError(f"{folder}: manifest says {manifest.get('steps')} steps, the "
                        f"arrays hold {arrays['frames'].shape[0]}; the dataset is corrupt")
    return Demos(manifest=manifest, **arrays)


def split_episodes(demos: Demos, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train step indices, validation step indices): whole episodes go to one side.

    Splitting by episode (not by step) keeps near-duplicate neighbouring frames out of the
    validation set; with a single episode, its steps are split instead."""
    if not 0.0 < val_fraction < 1.0:
        raise GTRLError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    e = demos.episodes
    if e >= 2:
        order = rng.permutation(e)
        n_val = min(e - 1, max(1, int(round(val_fraction * e))))
        val_eps = np.zeros(e, bool)
        val_eps[order[:n_val]] = True
        ep_of_step = np.repeat(np.arange(e), np.diff(demos.episode_start))
        is_val = val_eps[ep_of_step]
    else:
        if demos.steps < 2:
            raise GTRLError("need at least 2 demonstration steps to split train/validation")
        is_val = np.zeros(demos.steps, bool)
        is_val[rng.permutation(demos.steps)[:max(1, int(round(val_fraction * demos.steps)))]] = True
    steps = np.arange(demos.steps)
    return steps[~is_val], steps[is_val]


# ----------------------------------------------------------------------------- collection

def collect(env, expert, world_name: str, episodes: int, seed: int = 0, noise: float = 0.0,
            batch: int = 50, keep_failed: bool = False, max_attempts: int | None = None,
            jit_options: dict | None = None):
    """Run the expert until `episodes` are kept. Returns (frames, goal, action, episode_start, stats)."""
    if not (isinstance(episodes, int) and episodes >= 1):
        raise GTRLError(f"episodes must be an integer >= 1, got {episodes!r}")
    if not (isinstance(batch, int) and batch >= 1):
        raise GTRLError(f"batch must be an integer >= 1, got {batch!r}")
    if not (noise >= 0 and np.isfinite(noise)):
        raise GTRLError(f"noise must be >= 0, got {noise}")
    batch = min(batch, episodes)
    max_attempts = max_attempts or 4 * episodes + batch
    run = jax.jit(lambda k: rollout(env, expert, k, env.config.max_steps, noise, record=True),
                  **(jit_options or {}))
    base = jax.random.PRNGKey(seed)
    frames, goals, actions, lengths = [], [], [], []
    attempts, outcomes, i = 0, [], 0
    while len(lengths) < episodes:
        if attempts >= max_attempts:
            raise GTRLError(f"the expert kept only {len(lengths)} of {attempts} episodes in world "
                            f"{world_name!r} (outcomes: {np.bincount(outcomes, minlength=4)[1:]} "
                            f"success/collision/time-out); check the world or the expert's settings")
        keys = jax.random.split(jax.random.fold_in(base, i), batch)
        out = jax.tree_util.tree_map(np.asarray, run(keys))
        i += 1
        attempts += batch
        outcomes += out["outcome"].tolist()
        for e in range(batch):
            if len(lengths) >= episodes:
                break
            if out["outcome"][e] != 1 and not keep_failed:
                continue
            n = int(out["steps"][e])
            if n == 0:
                continue
            frames.append(out["frame"][:n, e])
            goals.append(out["goal"][:n, e])
            actions.append(out["action"][:n, e])
            lengths.append(n)
    oc = np.bincount(np.asarray(outcomes), minlength=4)
    stats = {"attempts": attempts, "success": int(oc[1]), "collision": int(oc[2]),
             "timeout": int(oc[3] + oc[0]), "expert_success_rate": float(oc[1] / attempts)}
    start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return (np.concatenate(frames), np.concatenate(goals), np.concatenate(actions), start, stats)


__all__ = ["Demos", "save", "load", "validate", "split_episodes", "collect", "FORMAT"]
