"""Learning curves of training runs: per-seed success and return per chunk, against env steps
and against episodes, their summary numbers and the methods figure.

Definitions (the study's, written here because the paper gives only curves):
- success/return per chunk: the training episodes that ended in that chunk (stochastic policy),
  per seed, then the mean over seeds with its 95 % bootstrap CI (the seeds resampled per chunk,
  eval/study/stats.py);
- area under the success curve (AUC): the mean success over the run, i.e. the trapezoid integral
  of the seed-mean success over env steps divided by the steps covered (1 = success from the
  first chunk on);
- steps to X % success: the env steps of the first chunk whose seed-mean success reaches X
  (None if never);
- training efficiency of A over B: AUC_A / AUC_B - 1 (in %): how much more success A has
  collected over the same env steps. The paper reports "+129 % / +86 %" (GoT-SAC vs ViT-SAC /
  ConvNet-SAC) from its reward curves without a formula; this is the closest reading. Its CI:
  the seeds of A and of B resampled independently (stats.compare, kind "ratio");
- per seed (the replicates of every comparison): the AUC of that seed's curve, and its final
  success = the mean success of the last tenth of the run's chunks (at least one; the last
  chunk alone may have no finished episode).
"""
from __future__ import annotations

import math

import numpy as np

from eval.figures import save_figure
from eval.study import stats
from eval.study.stats import curve_band
from train.run_log import read_csv


def seed_curves(run_dir) -> dict:
    """{"env_steps" (C,), "episodes" (S, C) cumulative, "success" (S, C), "return" (S, C)}."""
    rows = read_csv(f"{run_dir}/metrics_per_seed.csv")
    steps = sorted({r["env_steps"] for r in rows})
    seeds = sorted({int(r["seed"]) for r in rows})
    grid = {k: np.full((len(seeds), len(steps)), np.nan) for k in ("episodes", "success_rate", "return")}
    for r in rows:
        i, j = seeds.index(int(r["seed"])), steps.index(r["env_steps"])
        for k in grid:
            grid[k][i, j] = r[k]
    return {"env_steps": np.asarray(steps), "episodes": np.nancumsum(grid["episodes"], axis=1),
            "success": grid["success_rate"], "return": grid["return"]}


def auc(steps, values) -> float:
    """Trapezoid mean of values over steps (NaN chunks skipped); see the module docstring."""
    steps, values = np.asarray(steps, float), np.asarray(values, float)
    ok = np.isfinite(values)
    if ok.sum() < 2:
        return float(values[ok][0]) if ok.any() else math.nan
    s, v = steps[ok], values[ok]
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(s)) / (s[-1] - s[0]))


def steps_to(steps, values, level: float):
    """Env steps of the first point with values >= level, or None."""
    for s, v in zip(steps, values):
        if np.isfinite(v) and v >= level:
            return int(s)
    return None


def final_per_seed(values) -> np.ndarray:
    """Per seed (rows of (S, C)), the mean of the last max(1, C // 10) chunks (NaN skipped)."""
    v = np.asarray(values, float)
    tail = v[:, -max(1, v.shape[1] // 10):]
    with np.errstate(all="ignore"):
        return np.array([np.nanmean(r) if np.isfinite(r).any() else math.nan for r in tail])


def summary(curves: dict) -> dict:
    """The table numbers of one method's seed curves (seed-mean curve), and per seed the AUC
    and final success (the replicates of the report's comparisons)."""
    mean = np.nanmean(curves["success"], axis=0)
    return {"auc_success": auc(curves["env_steps"], mean),
            "auc_per_seed": [auc(curves["env_steps"], row) for row in curves["success"]],
            "final_success_per_seed": final_per_seed(curves["success"]).tolist(),
            "steps_to_50": steps_to(curves["env_steps"], mean, 0.5),
            "steps_to_80": steps_to(curves["env_steps"], mean, 0.8),
            "final_success": float(mean[-1]), "final_return": float(np.nanmean(curves["return"][:, -1])),
            "seeds": int(curves["success"].shape[0])}


def efficiency(a: dict, b: dict) -> float:
    """Training efficiency of A over B in % (AUC ratio - 1); NaN when B's AUC is 0."""
    if not b["auc_success"] or not math.isfinite(b["auc_success"]):
        return math.nan
    return 100.0 * (a["auc_success"] / b["auc_success"] - 1.0)


def efficiency_ci(a: dict, b: dict) -> dict:
    """Training efficiency of A over B (summaries) with its 95 % CI, in %: stats.compare of the
    per-seed AUCs, kind "ratio" ({"effect", "ci", "p_improvement", ...}, scaled to %)."""
    out = stats.compare(a["auc_per_seed"], b["auc_per_seed"], kind="ratio")
    out["effect"] = 100.0 * out["effect"]
    out["ci"] = None if out["ci"] is None else [100.0 * c for c in out["ci"]]
    return out


def curves_figure(curves_by_method: dict, labels: dict, path, title: str) -> None:
    """2 x 2 figure: success and return vs env steps and vs episodes, the mean over seeds and
    its 95 % bootstrap CI band (stats.curve_band)."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    fig, axes = plt.subplots(2, 2, figsize=(10, 6.4))
    for i, (name, c) in enumerate(curves_by_method.items()):
        for row, (key, label) in enumerate((("success", "success rate"), ("return", "episode return"))):
            m, band = curve_band(c[key])
            for col, x in enumerate((c["env_steps"], np.nanmean(c["episodes"], axis=0))):
                ax = axes[row, col]
                ax.plot(x, m, color=f"C{i}", label=labels.get(name, name))
                ax.fill_between(x, band[0], band[1], color=f"C{i}", alpha=0.2)
                ax.set_xlabel("env steps per agent" if col == 0 else "training episodes per agent")
                ax.set_ylabel(label)
                ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{title}\nbands: 95 % bootstrap CI of the mean over seeds", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
