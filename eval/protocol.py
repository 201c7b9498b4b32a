"""The paper's evaluation protocol: fixed start/goal sets, deterministic policy, all envs at once.

For a world, evaluation seed s (0..num_seeds-1) and episode e (0..episodes-1), the episode
starts from `env.reset(evaluation_key(world, s, e))`: the start pose and goal depend only on the
world's name, s and e, never on the policy or the run, so every policy meets the same
`num_seeds × episodes` pairs (paper: 20 × 50). Every episode runs once with the deterministic
action tanh(mean) until it ends (goal, collision or time-out; no auto-reset): all in parallel,
one env each, or on a CPU through a queue of fewer envs (envs/rollout.py: the same episodes).

Per evaluation seed: success, collision and time-out rates and mean return over its episodes;
path length (m) and time (s = steps × dt) averaged over its *successful* episodes (NaN when it
has none), as the paper reports them for reached goals.
"""
from __future__ import annotations

import json
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from envs.rollout import default_slots, run_episodes
from gtrl_common.atomic import write_atomic
from gtrl_common.errors import check

EVAL_SEED_BASE = 1_000_003    # keeps evaluation keys away from training seeds 0, 1, 2, ...
RATES = ("success", "collision", "timeout")


def world_tag(world: str) -> int:
    """A stable 31-bit number per world name (crc32), so each world has its own fixed set."""
    return zlib.crc32(str(world).encode("utf-8")) & 0x7FFFFFFF


def evaluation_keys(world: str, num_seeds: int, episodes: int) -> jax.Array:
    """PRNG keys (num_seeds, episodes, 2) of the fixed evaluation set of `world`."""
    check(num_seeds >= 1 and episodes >= 1,
          f"need >= 1 evaluation seed and episode, got {num_seeds} x {episodes}")
    base = jax.random.fold_in(jax.random.PRNGKey(EVAL_SEED_BASE), world_tag(world))
    per_seed = jax.vmap(lambda s: jax.random.fold_in(base, s))(jnp.arange(num_seeds))
    return jax.vmap(lambda k: jax.vmap(lambda e: jax.random.fold_in(k, e))(
        jnp.arange(episodes)))(per_seed)


def rollout(env, nets, params, keys, max_steps: int):
    """Run one deterministic episode per key (flat (N, 2) keys); returns per-episode arrays.
    On a CPU a large set runs through a queue of envs (envs.rollout.default_slots)."""
    return run_episodes(env, keys, max_steps,
                        lambda state, t: (nets.deterministic_action(params, state.obs), None),
                        slots=default_slots(keys.shape[0]))


_RUNNERS: dict = {}


def _identity(env, nets) -> tuple:
    """What a compiled rollout depends on: the world and env config, the network config and
    image shape (equal ones compile to the same program), else the objects themselves."""
    env_id = (env.world, env.config) if hasattr(env, "world") and hasattr(env, "config") else id(env)
    nets_id = ((type(nets).__name__, nets.config, getattr(nets, "image_shape", None))
               if hasattr(nets, "config") else id(nets))
    return env_id, nets_id


def _runner(env, nets, max_steps, jit_options):
    """One jitted rollout per (world + env config, network config, horizon): every agent, and
    every policy of the same architecture (GoT-SAC and GTRL, say), reuses its compilation."""
    key = (*_identity(env, nets), max_steps, repr(jit_options))
    if key not in _RUNNERS:
        _RUNNERS[key] = (env, nets, jax.jit(lambda p, k: rollout(env, nets, p, k, max_steps),
                                            **(jit_options or {})))
    return _RUNNERS[key][2]


def clear_runners() -> None:
    """Forget the compiled rollouts _runner built."""
    _RUNNERS.clear()


def cached_runners() -> int:
    """How many compiled rollouts _runner holds."""
    return len(_RUNNERS)


def summarise(episodes: dict, num_seeds: int, per_seed: int, dt: float) -> list[dict]:
    """Per-evaluation-seed statistics from flat per-episode numpy arrays."""
    rows = []
    for s in range(num_seeds):
        sl = slice(s * per_seed, (s + 1) * per_seed)
        outcome = episodes["outcome"][sl]
        ok = outcome == 1
        row = {"seed": s, "episodes": per_seed,
               "success": float(np.mean(ok)), "collision": float(np.mean(outcome == 2)),
               "timeout": float(np.mean((outcome == 3) | (outcome == 0))),
               "return": float(np.mean(episodes["return"][sl])),
               "path_length": float(np.mean(episodes["path_length"][sl][ok])) if ok.any() else math.nan,
               "time_s": float(np.mean(episodes["steps"][sl][ok]) * dt) if ok.any() else math.nan}
        rows.append(row)
    return rows


CPU_BATCH = 256
"""Episodes per compiled call on a CPU (a queue of default_slots(256) = 64 envs each): a
progress bar moves every batch. On an accelerator the whole set runs in one call (a wider
batch costs little there)."""


def batch_size(episodes: int) -> int:
    """Episodes per call of `evaluate` for a set of `episodes` (see CPU_BATCH)."""
    return episodes if jax.default_backend() != "cpu" else min(episodes, CPU_BATCH)


def evaluate(env, nets, params, world: str, max_steps: int, dt: float, num_seeds: int = 20,
             episodes: int = 50, jit_options: dict | None = None, progress=None) -> dict:
    """The protocol for one policy (`params` of one agent). Returns a JSON-ready dict.
    The episodes run `batch_size(...)` at a time (the same batches with or without a progress
    bar); `progress(n)`, if given, is called with the number of episodes each batch finished."""
    keys = evaluation_keys(world, num_seeds, episodes).reshape(-1, 2)
    run = _runner(env, nets, max_steps, jit_options)
    out = run_in_batches(lambda k: run(params, k), keys, batch_size(keys.shape[0]), progress)
    return result(out, world, num_seeds, episodes, dt)


def result(out: dict, world: str, num_seeds: int, episodes: int, dt: float) -> dict:
    """The protocol's JSON-ready result from per-episode numpy arrays of the fixed set."""
    rows = summarise(out, num_seeds, episodes, dt)
    return {"world": world, "num_seeds": num_seeds, "episodes_per_seed": episodes,
            "per_seed": rows, "summary": aggregate(rows),
            "unfinished_episodes": int(out["unfinished"].sum()),
            "start_pose": out["start_pose"].tolist(), "goal_xy": out["goal_xy"].tolist()}


def run_in_batches(run, keys, batch: int, progress=None) -> dict:
    """Per-episode numpy results of `run((B, 2) keys)` over (N, 2) keys, `batch` episodes a
    call (episode axis first). The last call is padded with the first key, so one compilation
    serves all; the result is trimmed back to N. `progress(n)`: called after each call with
    the number of real (not padding) episodes it ran."""
    n = keys.shape[0]
    batch = max(1, min(batch, n))
    pad = -n % batch
    keys = jnp.concatenate([keys, jnp.repeat(keys[:1], pad, axis=0)]) if pad else keys
    parts = []
    for i in range(0, keys.shape[0], batch):
        parts.append(jax.tree_util.tree_map(np.asarray, run(keys[i:i + batch])))
        if progress is not None:
            progress(min(batch, n - i))
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}


def aggregate(rows: list[dict]) -> dict:
    """Mean and std over evaluation seeds of every per-seed statistic."""
    out = {}
    for key in RATES + ("return", "path_length", "time_s"):
        v = np.array([r[key] for r in rows], np.float64)
        ok = np.isfinite(v)
        out[key] = {"mean": float(v[ok].mean()) if ok.any() else math.nan,
                    "std": float(v[ok].std()) if ok.any() else math.nan}
    return out


NO_VALUE = "–"
"""What a table shows for a statistic that has no value (NaN)."""


def format_table(results: list[dict], labels: list[str]) -> str:
    """Plain-text table: one block per policy (per-seed rows, then mean and std over seeds)."""
    keys = RATES + ("return", "path_length", "time_s")
    head = f"{'seed':>6} {'success':>8} {'collision':>9} {'timeout':>8} {'return':>9} " \
           f"{'path m':>7} {'time s':>7}"

    def num(v, width: int, digits: int) -> str:
        # NaN (no successful episode: no path length or time) reads as a dash, not "nan"
        return f"{v:>{width}.{digits}f}" if math.isfinite(v) else f"{NO_VALUE:>{width}}"

    def line(name, v):
        return (f"{name:>6} {num(v['success'], 8, 2)} {num(v['collision'], 9, 2)} "
                f"{num(v['timeout'], 8, 2)} {num(v['return'], 9, 1)} "
                f"{num(v['path_length'], 7, 2)} {num(v['time_s'], 7, 1)}")

    lines = []
    for label, res in zip(labels, results):
        lines.append(f"{label}: world {res['world']}, {res['num_seeds']} seeds x "
                     f"{res['episodes_per_seed']} episodes (path/time: successful episodes)")
        lines.append(head)
        lines += [line(str(r["seed"]), r) for r in res["per_seed"]]
        s = res["summary"]
        lines.append(line("mean", {k: s[k]["mean"] for k in keys}))
        lines.append(line("std", {k: s[k]["std"] for k in keys}))
        lines.append("")
    return "\n".join(lines)


def json_ready(x):
    """A payload with NaN/inf as null (strict JSON), tuples as lists."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    return x


def write_json(path, payload) -> None:
    """Write `payload` as JSON, atomically (temp file + rename), NaN/inf as null."""
    text = json.dumps(json_ready(payload), indent=1)
    write_atomic(path, lambda f: f.write(text.encode()))
