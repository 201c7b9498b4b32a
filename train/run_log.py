"""Run-folder logging between compiled chunks: metrics.csv, TensorBoard, learning curve, progress bar.

Files in RUN/:
- metrics.csv: one row per chunk, means over seeds (and `_std` spreads) of env steps, episodes,
  mean return, success / collision / time-out rates, mean episode length (steps) and path
  length (metres driven), losses, α, mean Q, steps/s.
- metrics_per_seed.csv: the same per (chunk, seed), long format.
- tb/: TensorBoard events (tensorboardX): seed means plus per-seed returns.
- learning_curve.png: mean episode return and success rate vs env steps, mean ± std over seeds
  (over each combination's agents, one line each, for a hyper-parameter sweep).
- sweep.csv (a sweep only): which agent runs which combination of the swept values.
- eval_success / eval_return columns (and TensorBoard eval/*): the chunks followed by an
  evaluation on the fixed set (cfg.eval_every); empty otherwise.
A chunk whose losses are NaN/inf raises `TrainingDiverged` before anything of it is saved, so
the last checkpoint stays the last good one.

A resumed run whose metrics.csv is gone rebuilds it from metrics_per_seed.csv (timing columns
empty); rows that cannot be rebuilt are not pretended: the file goes on from the resumed chunk,
a warning says which chunks are lost, and RUN/metrics_incomplete.txt records it.
"""
from __future__ import annotations

import csv
import io
import math
import pathlib
import sys
import time
import warnings

import numpy as np
from tqdm import tqdm

from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError

LOSS_KEYS = ("critic_loss", "actor_loss", "alpha_loss")
COLUMNS = ("chunk", "env_steps", "episodes", "return", "return_std", "success_rate",
           "success_rate_std", "collision_rate", "timeout_rate", "episode_length",
           "path_length", "critic_loss", "actor_loss", "alpha_loss", "alpha", "q", "entropy",
           "steps_per_s", "updates_per_s", "wall_s", "eval_success", "eval_success_std",
           "eval_return")
SEED_COLUMNS = ("chunk", "seed", "env_steps", "episodes", "return", "success_rate",
                "collision_rate", "timeout_rate", "episode_length", "path_length", "critic_loss",
                "actor_loss", "alpha_loss", "alpha", "q", "entropy", "eval_success",
                "eval_return")
EVAL_KEYS = ("eval_success", "eval_success_std", "eval_return")
INCOMPLETE = "metrics_incomplete.txt"


class TrainingDiverged(GTRLError):
    """A loss became NaN/inf: training stops; the last checkpoint is the last good state."""


def check_finite(chunk: int, metrics: dict, hint: str = "", combos=None,
                 has_checkpoint: bool = True) -> None:
    """Raise TrainingDiverged if any seed's loss of this chunk is NaN or inf; `hint` names a
    likelier cause than the learning rates (pre-trained weights, say); `combos`: each agent's
    sweep combination label (a sweep's run); `has_checkpoint`: whether the run saved one (else
    the way on is a fresh start, not a resume)."""
    for key in LOSS_KEYS:
        values = np.asarray(metrics[key], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            then = "resume" if has_checkpoint else \
                "start afresh in that folder (the same command without --resume)"
            cause = (f"Check them first ({hint}); then lower the learning rates or check the "
                     f"reward scale" if hint else
                     f"Lower the learning rates or check the reward scale, then {then}")
            which = ""
            if combos:
                which = ": " + ", ".join(sorted({combos[i] for i in bad}))
                cause = ("A resumed run keeps its sweep: start a new run without the diverging "
                         "combination(s) (RUN/sweep.csv lists them)")
            state = ("the newest checkpoint is the last good state" if has_checkpoint else
                     "no checkpoint was saved yet")
            raise TrainingDiverged(
                f"{key} became {values[bad[0]]} in chunk {chunk} (seed(s) {bad.tolist()}{which}); "
                f"stopped without saving this chunk, {state}. {cause}")


def per_seed_rows(chunk: int, metrics: dict) -> list[dict]:
    """Per-seed dicts of the logged quantities from a chunk's (seeds,) metric arrays."""
    m = {k: np.asarray(v, np.float64) for k, v in metrics.items()}
    episodes = m["episodes"]
    with np.errstate(invalid="ignore", divide="ignore"):
        ret = np.where(episodes > 0, m["return_sum"] / episodes, np.nan)
        rate = {k: np.where(episodes > 0, m[k] / episodes, np.nan)
                for k in ("success", "collision", "timeout")}
        length = np.where(episodes > 0, m["length_sum"] / episodes, np.nan)
        path = np.where(episodes > 0, m["path_sum"] / episodes, np.nan)
    rows = []
    for s in range(len(episodes)):
        rows.append({"chunk": chunk, "seed": s, "env_steps": int(m["env_steps"][s]),
                     "episodes": int(episodes[s]), "return": ret[s],
                     "success_rate": rate["success"][s], "collision_rate": rate["collision"][s],
                     "timeout_rate": rate["timeout"][s], "episode_length": length[s],
                     "path_length": path[s],
                     **{k: m[k][s] for k in ("critic_loss", "actor_loss", "alpha_loss",
                                             "alpha", "q", "entropy")},
                     "eval_success": math.nan, "eval_return": math.nan})
    return rows


def sweep_groups(cfg) -> list[tuple[str, list[int]]]:
    """(label, agent indices) per combination of cfg's sweep; one group of every agent
    without a sweep."""
    settings = cfg.sweep_settings
    if settings == [{}]:
        return [(f"mean of {cfg.seeds} seed(s)", list(range(cfg.seeds)))]
    return [(" ".join(f"{k}={v:g}" for k, v in setting.items()),
             list(range(i, cfg.seeds, len(settings)))) for i, setting in enumerate(settings)]


def write_sweep_table(cfg, path) -> None:
    """sweep.csv: agent, combination and every swept value per agent (atomically)."""
    settings = cfg.sweep_settings
    names = list(settings[0])

    def fill(f):
        w = csv.writer(f)
        w.writerow(["agent", "combination", *names])
        for agent in range(cfg.seeds):
            combo = agent % len(settings)
            w.writerow([agent, combo, *(settings[combo][n] for n in names)])

    write_csv_atomic(path, fill)


def write_csv_atomic(path, fill) -> None:
    """Call `fill(text_file)` to write the CSV at `path` (gtrl_common.atomic.write_atomic)."""
    def write(f):
        text = io.TextIOWrapper(f, encoding="utf-8", newline="")
        fill(text)
        text.flush()
        text.detach()           # write_atomic still fsyncs and closes the binary file

    write_atomic(path, write)


def by_group(rows: list[dict], groups) -> list[dict]:
    """Per group: label, agents, and the mean over its agents of the rows' return and rates."""
    out = []
    for label, agents in groups:
        mine = [r for r in rows if r["seed"] in agents]
        out.append({"label": label, "agents": len(mine),
                    **{k: _nanmean([r[k] for r in mine])
                       for k in ("return", "success_rate", "collision_rate", "timeout_rate")}})
    return out


def _nanmean(x):
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else math.nan


def _nanstd(x):
    x = np.asarray(x, np.float64)
    return float(np.nanstd(x)) if np.isfinite(x).any() else math.nan


def summary_row(rows: list[dict], steps_per_s: float, updates_per_s: float, wall_s: float) -> dict:
    """Seed-mean row of metrics.csv from the per-seed rows of one chunk."""
    out = {"chunk": rows[0]["chunk"], "env_steps": rows[0]["env_steps"],
           "episodes": int(sum(r["episodes"] for r in rows))}
    for key in ("return", "success_rate", "collision_rate", "timeout_rate", "episode_length",
                "path_length", "critic_loss", "actor_loss", "alpha_loss", "alpha", "q", "entropy"):
        # (path_length: absent from the per-seed rows of runs logged before it was)
        out[key] = _nanmean([r.get(key, math.nan) for r in rows])
    out["return_std"] = _nanstd([r["return"] for r in rows])
    out["success_rate_std"] = _nanstd([r["success_rate"] for r in rows])
    out.update(steps_per_s=steps_per_s, updates_per_s=updates_per_s, wall_s=wall_s)
    evals = [r.get("eval_success", math.nan) for r in rows]
    out.update(eval_success=_nanmean(evals), eval_success_std=_nanstd(evals),
               eval_return=_nanmean([r.get("eval_return", math.nan) for r in rows]))
    return out


def training_seconds(rows: list[dict]) -> float:
    """Wall seconds a run trained for, over all its pieces: `wall_s` counts from the start of
    the process that logged the row, so it falls back where a resumed piece begins; the total is
    the sum of each piece's last value (rows rebuilt without timings, NaN, are skipped)."""
    total, last = 0.0, 0.0
    for w in (float(r["wall_s"]) for r in rows):
        if not math.isfinite(w):
            continue
        if w < last:                    # a resumed piece started: the one before ended at `last`
            total += last
        last = w
    return total + last


def recover_missing(run_dir, start_chunk: int) -> list[str]:
    """Before a run resumes at `start_chunk`: rebuild a missing metrics.csv from
    metrics_per_seed.csv; for rows that are lost (the per-seed file, or both, missing) note
    them in RUN/metrics_incomplete.txt. Returns the warnings to show."""
    run_dir = pathlib.Path(run_dir)
    main, per_seed = run_dir / "metrics.csv", run_dir / "metrics_per_seed.csv"
    lost = f"chunks 0..{start_chunk - 1}" if start_chunk > 1 else "chunk 0"
    notes, marks = [], []
    if not per_seed.exists():
        notes.append(f"{per_seed} is missing: its rows of {lost} are lost; it goes on from "
                     f"chunk {start_chunk}")
        marks.append(f"{per_seed.name}: rows of {lost} lost (the file was missing when the "
                     f"run resumed at chunk {start_chunk}); tb/ may still hold them")
    if not main.exists() and per_seed.exists():
        by_chunk: dict[int, list[dict]] = {}
        for r in read_csv(per_seed):
            if r["chunk"] < start_chunk:
                by_chunk.setdefault(int(r["chunk"]), []).append(
                    {**r, "chunk": int(r["chunk"]), "env_steps": int(r["env_steps"]),
                     "episodes": int(r["episodes"])})
        rows = [summary_row(by_chunk[c], math.nan, math.nan, math.nan) for c in sorted(by_chunk)]

        def fill(f):
            w = csv.DictWriter(f, COLUMNS)
            w.writeheader()
            w.writerows(rows)

        write_csv_atomic(main, fill)
        notes.append(f"{main} was missing: rebuilt its rows of {lost} from {per_seed.name} "
                     f"(steps_per_s, updates_per_s and wall_s of those rows are empty)")
    elif not main.exists():
        notes.append(f"{main} is missing: its rows of {lost} are lost; it goes on from chunk "
                     f"{start_chunk}")
        marks.append(f"{main.name}: rows of {lost} lost (the file was missing when the run "
                     f"resumed at chunk {start_chunk}); tb/ may still hold them")
    if marks:
        with (run_dir / INCOMPLETE).open("a") as f:
            f.write("".join(m + "\n" for m in marks))
    return notes


def _rewrite_upto(path: pathlib.Path, columns, last_chunk: int) -> None:
    """Keep the header and rows with chunk <= last_chunk (a resumed run replays the rest)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["chunk"]) <= last_chunk]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerows(rows)


def read_csv(path) -> list[dict]:
    """Rows of a metrics csv with numbers as floats."""
    with open(path, newline="") as f:
        return [{k: float(v) if v not in ("", "nan") else math.nan for k, v in r.items()}
                for r in csv.DictReader(f)]


class RunLogger:
    """Writes one chunk at a time. Rows of chunks >= `start_chunk` already in the files (an
    interrupted run's chunks after its last checkpoint) are dropped: the resumed run redoes
    them. `enabled=False` (non-lead hosts) only checks for NaN."""

    def __init__(self, run_dir, total_steps: int, num_seeds: int, start_chunk: int = 0,
                 start_steps: int = 0, progress: bool = True, tensorboard: bool = True,
                 enabled: bool = True, diverged_hint: str = "", groups=None):
        self.dir = pathlib.Path(run_dir)
        self.groups = groups           # a sweep's sweep_groups: the learning curve's lines
        # a sweep's run: each agent's combination, named when it diverges
        self.combos = {a: label for label, agents in groups for a in agents} if groups else None
        self.last_rows: list[dict] = []
        self.diverged_hint = diverged_hint
        self.enabled = enabled
        self.csv = self.dir / "metrics.csv"
        self.seed_csv = self.dir / "metrics_per_seed.csv"
        self.num_seeds = num_seeds
        self._tb = None
        self._bar = None
        self._bar_args = None
        self._t0 = time.perf_counter()
        if not enabled:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        if start_chunk > 0:
            for note in recover_missing(self.dir, start_chunk):
                print(f"gtrl train: warning: {note}", file=sys.stderr)
        _rewrite_upto(self.csv, COLUMNS, start_chunk - 1)
        _rewrite_upto(self.seed_csv, SEED_COLUMNS, start_chunk - 1)
        if tensorboard:
            from tensorboardX import SummaryWriter  # start-up: tensorboardX only with --tensorboard
            self._tb = SummaryWriter(str(self.dir / "tb"))
        # the bar appears after the first chunk, not at 0 % with a compile-time ETA
        self._bar_args = dict(total=total_steps, initial=start_steps) if progress else None

    has_checkpoint = True    # set by the run: whether it saved (or resumed from) a checkpoint

    def check(self, chunk: int, metrics: dict) -> None:
        """TrainingDiverged if this chunk's losses are not finite (see check_finite)."""
        check_finite(chunk, metrics, self.diverged_hint, self.combos, self.has_checkpoint)

    def log_chunk(self, chunk: int, metrics: dict, steps_this_chunk: int,
                  updates_this_chunk: int, seconds: float, evaluation=None) -> dict:
        """Check, write and display one chunk; `metrics` maps names to (seeds,) arrays;
        `evaluation`: per agent {"success", "return"} on the fixed set, if one ran."""
        self.check(chunk, metrics)
        rows = per_seed_rows(chunk, metrics)
        for row, result in zip(rows, evaluation or ()):
            row.update(eval_success=float(result["success"]), eval_return=float(result["return"]))
        self.last_rows = rows
        if not self.enabled:
            return summary_row(rows, 0.0, 0.0, 0.0)
        agg = self.num_seeds / max(seconds, 1e-9)
        summary = summary_row(rows, steps_this_chunk * agg, updates_this_chunk * agg,
                              time.perf_counter() - self._t0)
        for path, columns, data in ((self.csv, COLUMNS, [summary]),
                                    (self.seed_csv, SEED_COLUMNS, rows)):
            new = not path.exists()
            with path.open("a", newline="") as f:
                w = csv.DictWriter(f, columns)
                if new:
                    w.writeheader()
                w.writerows(data)
        if self._tb is not None:
            step = summary["env_steps"]
            for key in COLUMNS[2:]:
                if math.isfinite(summary[key]):
                    tag = f"eval/{key[5:]}" if key in EVAL_KEYS else f"train/{key}"
                    self._tb.add_scalar(tag, summary[key], step)
            for r in rows:
                for key in ("return", "eval_success"):
                    if math.isfinite(r[key]):
                        self._tb.add_scalar(f"seed_{r['seed']}/{key}", r[key], step)
            self._tb.flush()
        if self._bar is None and self._bar_args is not None:
            args = self._bar_args          # starts after this chunk: its rate leaves out compiling
            self._bar = tqdm(total=args["total"], initial=args["initial"] + steps_this_chunk,
                             unit="step", dynamic_ncols=True, desc="env steps/agent")
        elif self._bar is not None:
            self._bar.update(steps_this_chunk)
        if self._bar is not None:
            shown = dict(steps_s=f"{summary['steps_per_s']:.0f}", ret=f"{summary['return']:.1f}",
                         success=f"{summary['success_rate']:.2f}")
            if math.isfinite(summary["eval_success"]):
                shown["eval"] = f"{summary['eval_success']:.2f}"
            self._bar.set_postfix(**shown)
        return summary

    def close(self):
        if self._bar is not None:
            self._bar.close()
        if self._tb is not None:
            self._tb.close()
        if self.enabled and self.seed_csv.exists():
            plot_learning_curve(self.seed_csv, self.dir / "learning_curve.png", self.groups)


def plot_learning_curve(seed_csv, png_path, groups=None) -> None:
    """Episode return and success rate vs env steps: mean over seeds ± one std; `groups`
    ([(label, seed indices)], sweep_groups): one line and band per group."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    rows = read_csv(seed_csv)
    if not rows:
        return
    steps = sorted({r["env_steps"] for r in rows})
    seeds = sorted({int(r["seed"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    groups = groups or [(f"mean of {len(seeds)} seed(s)", seeds)]
    for ax, key, label in ((axes[0], "return", "episode return"),
                           (axes[1], "success_rate", "success rate")):
        grid = np.full((len(seeds), len(steps)), np.nan)
        for r in rows:
            grid[seeds.index(int(r["seed"])), steps.index(r["env_steps"])] = r[key]
        for g, (name, members) in enumerate(groups):
            sub = grid[[seeds.index(m) for m in members if m in seeds]]
            with np.errstate(invalid="ignore"), _quiet():
                mean, std = np.nanmean(sub, 0), np.nanstd(sub, 0)
            ax.plot(steps, mean, color=f"C{g % 10}", label=name)
            ax.fill_between(steps, mean - std, mean + std, color=f"C{g % 10}", alpha=0.2,
                            label="± std" if len(groups) == 1 else None)
        ax.set_xlabel("env steps per agent")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


class _quiet:
    """Silence numpy's 'mean of empty slice' for chunks without finished episodes."""

    def __enter__(self):
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)
