"""A grid of training runs (worlds x hyper-parameters x seeds) as trials, one after another or
on a Ray cluster (`gtrl sweep`).

A *trial* is one `gtrl train` run folder, OUT/trials/<id>/: one compiled program on one device
training `seeds` vmapped agents (agent i with seed + i), as `gtrl train` does. The grid gives
each trial its world and its values of any config field (`sac.actor_lr`, `batch_size`,
`env.pedestrians`, `model.blocks`, `seed`, ...; a SAC field also by its older flat name,
`actor_lr`); trials that differ only in `seed` are the
repeats of one *combination*. Everything about the sweep lives in OUT/:

- sweep.json: the spec (a resumed sweep must have the same one);
- trials/<id>/: each trial's run folder, plus result.json (atomic) once it has finished;
- results.csv: one row per (trial, agent): the last chunk's return and rates;
- summary.csv: one row per combination over its agents and repeats: mean, std, and the
  interquartile mean (IQM) with a 95 % percentile-bootstrap interval (scipy.stats), the
  aggregate that rliable recommends for few runs.

A finished trial (result.json present) is never run again; an interrupted one resumes from its
newest checkpoint (train.run.train(resume=True)); one that stopped before its first checkpoint
starts afresh in its folder. With Ray, OUT must be on a filesystem that every node sees.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import pathlib
import re
import time
import tomllib
import typing

import numpy as np
from scipy import stats

from envs.env_config import EnvConfig
from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.sac_config import SACConfig
from train import compile_cache, run as run_lib, train_config as tc
from train.checkpoint import finished_checkpoints
from train.run_log import read_csv

ROW_KEYS = ("env_steps", "return", "success_rate", "collision_rate", "timeout_rate",
            "episode_length")
SUMMARY_KEYS = ("return", "success_rate", "collision_rate")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What a sweep trains: a preset with fixed overrides, and the grid of trials."""
    preset: str = "paper"
    """Starting configuration of every trial (train/train_config.py PRESETS)."""
    seeds: int = 1
    """Agents per trial, vmapped in its one program (agent i: seed + i)."""
    worlds: tuple[str, ...] = ()
    """Worlds, one set of trials each; empty = the preset's world."""
    grid: tuple[tuple[str, tuple], ...] = ()
    """(field, values) pairs: every combination is a trial; fields as `gtrl train` flags without
    dashes (sac.actor_lr, env.pedestrians, model.blocks, seed)."""
    fixed: tuple[tuple[str, typing.Any], ...] = ()
    """(field, value) overrides shared by every trial (total_steps, env.image_width, ...)."""

    def to_dict(self) -> dict:
        return {"preset": self.preset, "seeds": self.seeds, "worlds": list(self.worlds),
                "grid": {k: list(v) for k, v in self.grid}, "fixed": dict(self.fixed)}

    @staticmethod
    def from_dict(d: dict) -> "SweepSpec":
        unknown = sorted(set(d) - {"preset", "seeds", "worlds", "grid", "fixed"})
        if unknown:
            raise GTRLError(f"sweep spec: unknown key(s) {unknown}; expected preset, seeds, "
                            f"worlds, grid (field = [values]) and fixed (field = value)")
        grid = d.get("grid", {})
        fixed = d.get("fixed", {})
        if not isinstance(grid, dict) or not isinstance(fixed, dict):
            raise GTRLError("sweep spec: `grid` and `fixed` are tables (field = ...)")
        grid = _flatten(grid)    # (a TOML `sub.field = [...]` is a sub-table: checked flat)
        for name, values in grid.items():
            if not isinstance(values, list) or not values:
                raise GTRLError(f"sweep spec: grid.{name} must be a non-empty list of values")
        worlds = d.get("worlds", [])
        if isinstance(worlds, str):
            worlds = [worlds]
        spec = SweepSpec(preset=str(d.get("preset", "paper")), seeds=d.get("seeds", 1),
                         worlds=tuple(worlds),
                         grid=tuple((k, tuple(v)) for k, v in grid.items()),
                         fixed=tuple(_flatten(fixed).items()))
        if not isinstance(spec.seeds, int) or spec.seeds < 1:
            raise GTRLError(f"sweep spec: seeds must be an integer >= 1, got {spec.seeds!r}")
        return spec


def _flatten(table: dict, prefix: str = "") -> dict:
    """TOML sub-tables ([grid.env]) to dotted names (env.pedestrians)."""
    out = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}".replace("-", "_")] = v
    return out


def load_spec(path) -> SweepSpec:
    """A sweep spec from a TOML file (see docs: preset, seeds, worlds, [grid], [fixed])."""
    try:
        with open(path, "rb") as f:
            return SweepSpec.from_dict(tomllib.load(f))
    except OSError as e:
        raise GTRLError(f"cannot read sweep file {path} ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise GTRLError(f"sweep file {path} is not valid TOML ({e})") from None


def parse_value(text: str):
    """A --sweep value: int, float, true/false, else the string itself (a world name)."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_grid(entries) -> dict[str, list]:
    """{field: [values]} from NAME=V1,V2,... entries (`gtrl train --sweep` syntax)."""
    grid = {}
    for entry in entries:
        name, eq, values = str(entry).partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not name or not values:
            raise GTRLError(f"--sweep {entry!r}: expected NAME=V1,V2,... (e.g. sac.actor_lr=1e-3,3e-4 "
                            f"or env.pedestrians=0,8)")
        if name in grid:
            raise GTRLError(f"--sweep {entry!r}: {name} is swept twice")
        grid[name] = [parse_value(v.strip()) for v in values.split(",")]
    return grid


@dataclasses.dataclass(frozen=True)
class Trial:
    """One run of the grid."""
    index: int
    """Position in the grid (trials run and are listed in this order)."""
    values: tuple[tuple[str, typing.Any], ...]
    """(field, value) of this trial: its world first, then the grid's fields."""

    @property
    def name(self) -> str:
        """Folder name: index and values, filesystem-safe."""
        text = "-".join(f"{k}={v}" for k, v in self.values)
        return f"{self.index:03d}-" + re.sub(r"[^A-Za-z0-9_.=+-]", "_", text)[:100]

    @property
    def combination(self) -> str:
        """The label of its combination: its values without `seed` (repeats share it)."""
        return " ".join(f"{k}={v}" for k, v in self.values if k != "seed") or "all"


def trials(spec: SweepSpec) -> list[Trial]:
    """Every trial of the grid: worlds outermost, then the grid's fields in order."""
    axes = ([("world", spec.worlds)] if spec.worlds else []) + list(spec.grid)
    names = [a[0] for a in axes]
    return [Trial(i, tuple(zip(names, combo)))
            for i, combo in enumerate(itertools.product(*(a[1] for a in axes)))]


def trial_config(spec: SweepSpec, trial: Trial):
    """The TrainConfig of a trial (GTRLError naming the trial if it is not a valid one)."""
    parts = {"train": {}, "env": {}, "model": {}, "sac": {}}
    values = tc.legacy_overrides(dict((*spec.fixed, *trial.values)))   # flat actor_lr: sac's
    for name, value in values.items():
        group, dot, field = name.partition(".")
        if dot and group in ("env", "model", "sac"):
            parts[group][field] = value
        elif dot:
            raise GTRLError(f"sweep: field {name!r}: only env.*, model.* and sac.* fields are "
                            f"nested")
        else:
            parts["train"][name] = value
    for group, cls in (("train", tc.TrainConfig), ("env", EnvConfig), ("model", ModelConfig),
                       ("sac", SACConfig)):
        for field, value in parts[group].items():
            parts[group][field] = _typed(cls, field, value, group)
    parts["train"].update({f"sac.{k}": v for k, v in parts.pop("sac").items()})
    if "seeds" in parts["train"] or "sweep" in parts["train"]:
        raise GTRLError("sweep: set the agents per trial with `seeds = N` at the top of the "
                        "spec (or --seeds), not as a field; the grid replaces --sweep")
    parts["train"]["seeds"] = spec.seeds
    try:
        return tc.build(tc.preset(spec.preset), parts["train"], parts["env"], parts["model"])
    except GTRLError as e:
        raise GTRLError(f"sweep trial {trial.name}: {e}") from None


def _typed(cls, field: str, value, group: str):
    """value as the field's type (ints for float fields, lists for tuples)."""
    hints = typing.get_type_hints(cls)
    if field not in hints:
        prefix = "" if group == "train" else group + "."
        raise GTRLError(f"sweep: unknown field {prefix + field!r}; valid: "
                        f"{sorted(prefix + f for f in hints)}")
    tp = hints[field]
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typing.get_origin(tp) is tuple and isinstance(value, list):
        return tuple(value)
    return value


# ---- running trials -----------------------------------------------------------------------

def run_trial(spec_dict: dict, index: int, out: str) -> dict:
    """Run (or finish) one trial in this process; returns its result (also OUT/trials/<name>/
    result.json). Safe to call again: a finished trial is only read back."""
    compile_cache.enable()           # (a Ray worker is a process of its own)
    spec = SweepSpec.from_dict(spec_dict)
    trial = trials(spec)[index]
    folder = pathlib.Path(out) / "trials" / trial.name
    done = folder / "result.json"
    if done.is_file():
        return json.loads(done.read_text())
    cfg = trial_config(spec, trial)
    resume = bool(finished_checkpoints(folder))
    if folder.is_dir() and any(folder.iterdir()) and not resume \
            and not run_lib.restartable(folder):
        raise GTRLError(f"trial folder {folder} holds a run without a checkpoint to resume; "
                        f"delete it to run that trial again")
    t0 = time.perf_counter()
    run_lib.train(cfg, folder, resume=resume, preset=spec.preset)
    rows = _last_rows(folder / "metrics_per_seed.csv")
    result = {"index": index, "name": trial.name, "combination": trial.combination,
              "values": dict(trial.values), "seeds": [cfg.seed + r["seed"] for r in rows],
              "rows": rows, "wall_s": time.perf_counter() - t0}
    write_atomic(done, lambda f: f.write(json.dumps(result, indent=1).encode()))
    return result


def _last_rows(seed_csv: pathlib.Path) -> list[dict]:
    rows = read_csv(seed_csv)
    last = max(r["chunk"] for r in rows)
    return [{"seed": int(r["seed"]), **{k: r[k] for k in ROW_KEYS}}
            for r in rows if r["chunk"] == last]


def prepare(spec: SweepSpec, out, resume: bool) -> list[Trial]:
    """Check every trial's config, write (or compare) OUT/sweep.json; the trials."""
    out = pathlib.Path(out)
    grid = trials(spec)
    for trial in grid:
        trial_config(spec, trial)            # every trial valid before the first one runs
    saved = out / "sweep.json"
    if resume:
        if not saved.is_file():
            raise GTRLError(f"--resume: {out} has no sweep.json; is it a `gtrl sweep` folder?")
        old = json.loads(saved.read_text())
        if old != json.loads(json.dumps(spec.to_dict())):
            raise GTRLError(f"--resume: {out} holds another sweep (its sweep.json differs from "
                            f"this spec); resume it with its own spec or choose a new --out")
    else:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise GTRLError(f"--out {out} already exists and is not empty; pass --resume to "
                            f"continue that sweep or choose a new folder")
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(saved, lambda f: f.write(json.dumps(spec.to_dict(), indent=1).encode()))
    return grid


def run_local(spec: SweepSpec, out, grid: list[Trial], log=print) -> list[dict]:
    """Every trial in this process, one after another."""
    results = []
    for trial in grid:
        finished = (pathlib.Path(out) / "trials" / trial.name / "result.json").is_file()
        log(f"gtrl sweep: trial {trial.index + 1}/{len(grid)} {trial.name}"
            f"{' (finished before)' if finished else ''}")
        results.append(run_trial(spec.to_dict(), trial.index, str(out)))
    return results


def run_ray(spec: SweepSpec, out, grid: list[Trial], address: str | None = None,
            cpus: float = 1, gpus: float = 0, log=print) -> list[dict]:
    """Every unfinished trial as a Ray task (`cpus`/`gpus` each: one device per trial), queued
    on the cluster's resources; joins a running Ray (ray.init() done, or `address`, e.g.
    "auto"), else starts one on this machine."""
    try:
        import ray  # optional: the cluster extra
    except ImportError:
        raise GTRLError("--backend ray needs Ray: pip install 'gtrl-jax[cluster]' (or run "
                        "without --backend ray: the trials then run one after another "
                        "here)") from None
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=True)
    remote = ray.remote(run_trial).options(num_cpus=cpus, num_gpus=gpus, max_retries=0)
    out = str(pathlib.Path(out).absolute())
    results, pending = {}, {}
    for trial in grid:
        done = pathlib.Path(out) / "trials" / trial.name / "result.json"
        if done.is_file():
            results[trial.index] = json.loads(done.read_text())
        else:
            pending[remote.remote(spec.to_dict(), trial.index, out)] = trial
    log(f"gtrl sweep: {len(pending)} trial(s) queued on Ray ({len(results)} finished before)")
    failed = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        trial = pending.pop(ready[0])
        try:
            results[trial.index] = ray.get(ready[0])
            log(f"gtrl sweep: finished {trial.name} ({len(results)}/{len(grid)})")
        except Exception as e:  # noqa: BLE001 - a trial's failure is reported, the rest go on
            cause = getattr(e, "cause", None) or e
            failed.append(f"{trial.name}: {str(cause).strip().splitlines()[-1][:300]}")
    if failed:
        raise GTRLError(f"{len(failed)} trial(s) failed ({'; '.join(failed)}); the others' "
                        f"results are kept: fix the cause and run again with --resume")
    return [results[t.index] for t in grid]


# ---- the table ----------------------------------------------------------------------------

def write_tables(out, results: list[dict]) -> list[dict]:
    """OUT/results.csv (per trial and agent) and OUT/summary.csv (per combination); returns
    the summary rows."""
    out = pathlib.Path(out)
    fields = list(dict.fromkeys(k for r in results for k in r["values"]))
    rows = [{"trial": r["name"], "combination": r["combination"],
             **{k: r["values"].get(k, "") for k in fields}, "agent": row["seed"],
             "seed": seed, **{k: row[k] for k in ROW_KEYS}}
            for r in results for row, seed in zip(r["rows"], r["seeds"])]
    _write_csv(out / "results.csv", rows, write_atomic)
    summary = []
    for combo in dict.fromkeys(r["combination"] for r in results):
        mine = [row for row in rows if row["combination"] == combo]
        values = next(r["values"] for r in results if r["combination"] == combo)
        entry = {"combination": combo, **{k: v for k, v in values.items() if k != "seed"},
                 "agents": len(mine)}
        for key in SUMMARY_KEYS:
            entry.update(_stats(key, [row[key] for row in mine]))
        summary.append(entry)
    _write_csv(out / "summary.csv", summary, write_atomic)
    return summary


def _stats(key: str, values: list[float]) -> dict:
    """mean, std, IQM and its 95 % bootstrap interval of the finite values."""
    x = np.asarray([v for v in values if math.isfinite(v)], np.float64)
    out = {f"{key}_mean": math.nan, f"{key}_std": math.nan, f"{key}_iqm": math.nan,
           f"{key}_iqm_low": math.nan, f"{key}_iqm_high": math.nan}
    if x.size == 0:
        return out
    iqm = lambda a, axis=-1: stats.trim_mean(a, 0.25, axis=axis)   # noqa: E731
    out.update({f"{key}_mean": float(x.mean()), f"{key}_std": float(x.std()),
                f"{key}_iqm": float(iqm(x))})
    if x.size >= 2 and np.ptp(x) > 0:
        ci = stats.bootstrap((x,), iqm, n_resamples=2000, confidence_level=0.95,
                             method="percentile", rng=np.random.default_rng(0)).confidence_interval
        out.update({f"{key}_iqm_low": float(ci.low), f"{key}_iqm_high": float(ci.high)})
    elif x.size >= 2:                  # all equal: the interval is that value
        out.update({f"{key}_iqm_low": float(x[0]), f"{key}_iqm_high": float(x[0])})
    return out


def _write_csv(path: pathlib.Path, rows: list[dict], write_atomic) -> None:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, columns)
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, lambda f: f.write(buf.getvalue().encode()))


def run_sweep(spec: SweepSpec, out, resume: bool = False, backend: str = "local",
              address: str | None = None, cpus: float = 1, gpus: float = 0,
              log=print) -> list[dict]:
    """Prepare OUT, run every unfinished trial (backend "local" or "ray"), write the tables;
    returns the per-combination summary."""
    grid = prepare(spec, out, resume)
    if backend == "ray":
        results = run_ray(spec, out, grid, address, cpus, gpus, log)
    elif backend == "local":
        results = run_local(spec, out, grid, log)
    else:
        raise GTRLError(f"unknown sweep backend {backend!r}; choose local or ray")
    return write_tables(out, results)
