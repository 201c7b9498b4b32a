"""The study's statistics: interval estimates with rliable (Agarwal et al. 2021, "Deep RL at the
edge of the statistical precipice") and the verdict rule of the report's claims.

Every estimate here is a point value with a 95 % percentile bootstrap confidence interval:
- `interval(values)`: the mean (or `aggregate=iqm`, rliable's interquartile mean) of one
  method's per-run values, rliable's stratified bootstrap over runs;
- `compare(a, b)`: an effect of A over B from independent samples (two methods' training
  seeds): the difference of means, or the ratio of means − 1 (`kind="ratio"`, the study's
  training efficiency), each sample resampled on its own (rliable's
  StratifiedIndependentBootstrap); with it the probability of improvement P(A > B) (rliable:
  the Mann-Whitney U statistic / (n_a n_b), ties count 1/2) and its CI;
- `paired(a, b)`: the mean of paired differences a - b (the same evaluation episodes run
  with and without a change), rows resampled; with an (n, strata) array the rows are resampled
  within each stratum (rliable's stratified bootstrap: strata = the trained agents, fixed);
- `curve_band(values)`: per point of a learning curve the mean over seeds and its CI (the
  seeds resampled per point: rliable's practice for sample-efficiency curves);
- `performance_profile(scores, taus)`: rliable's score distribution, the fraction of runs
  (x tasks) scoring above each threshold, with CIs;
- `rank_correlation(x, y)`: Spearman's rho with rows (x, y) resampled together (arch's
  IIDBootstrap, the library rliable is built on).

The bootstrap is deterministic: rliable draws its indices from numpy's global generator, so each
call seeds it (and gives the caller's state back). A side with a single value is a constant
(one pre-trained policy, one planner): the CI then holds the other side's uncertainty only; with
a single value on every side there is no CI (None).

Verdict rule (`verdict`): a claim says an effect lies on one side of a null value (0 for a
difference or a ratio − 1). With the effect's 95 % CI [lo, hi]:
    holds           the CI lies strictly on the claimed side of the null (lo > null for
                    "greater", hi < null for "less");
    does not hold   the CI lies strictly on the other side;
    inconclusive    the CI contains the null, or there is no CI.
"""
from __future__ import annotations

import contextlib
import math
import warnings

from arch.bootstrap import IIDBootstrap
import numpy as np
from rliable import library, metrics
from scipy.stats import spearmanr

CONFIDENCE = 0.95
REPS = 2_000            # bootstrap replications (rliable's default for performance profiles;
                        # its interval default, 50 k, takes 25x the time for a 2nd decimal)
SEED = 0

HOLDS, FAILS, INCONCLUSIVE, NOT_RUN = "holds", "does not hold", "inconclusive", "not run"


@contextlib.contextmanager
def _seeded(seed: int):
    """numpy's global generator seeded for rliable's index draws, the caller's state restored."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _clean(values) -> np.ndarray:
    v = np.asarray(values, np.float64).reshape(-1)
    return v[np.isfinite(v)]


def _ci(arr) -> list[float]:
    lo, hi = np.asarray(arr, np.float64).reshape(2)
    return [float(lo), float(hi)]


def iqm(values) -> float:
    """rliable's interquartile mean (25 % trimmed mean) of one sample."""
    return float(metrics.aggregate_iqm(np.asarray(values, np.float64).reshape(-1, 1)))


def interval(values, aggregate: str = "mean", reps: int = REPS, seed: int = SEED) -> dict:
    """{"value", "ci" ([lo, hi] or None), "n"} of the mean / IQM of per-run `values`."""
    v = _clean(values)
    func = {"mean": lambda x: np.array([np.mean(x)]),
            "iqm": lambda x: np.array([metrics.aggregate_iqm(x)])}[aggregate]
    if v.size == 0:
        return {"value": math.nan, "ci": None, "n": 0}
    value = float(func(v[:, None])[0])
    if v.size < 2:
        return {"value": value, "ci": None, "n": int(v.size)}
    with _seeded(seed):
        _, ci = library.get_interval_estimates({"x": v[:, None]}, func, reps=reps,
                                               confidence_interval_size=CONFIDENCE)
    return {"value": value, "ci": _ci(ci["x"]), "n": int(v.size)}


def _effect(kind: str):
    if kind == "difference":
        return lambda a, b: np.mean(a) - np.mean(b)
    if kind == "ratio":      # mean(a) / mean(b) - 1; undefined (NaN) for mean(b) = 0
        return lambda a, b: np.mean(a) / np.mean(b) - 1.0 if np.mean(b) != 0 else np.nan
    raise ValueError(f"kind must be 'difference' or 'ratio', got {kind!r}")


def compare(a, b, kind: str = "difference", reps: int = REPS, seed: int = SEED) -> dict:
    """Effect of sample A over independent sample B (module docstring):
    {"effect", "ci", "n": [n_a, n_b], "kind", "p_improvement", "p_improvement_ci"}.
    A ratio is reported as a fraction (0.5 = +50 %); bootstrap replicates where B's mean is 0
    are dropped (NaN), and the CI is None when more than 5 % of them are."""
    a, b = _clean(a), _clean(b)
    out = {"kind": kind, "n": [int(a.size), int(b.size)], "effect": math.nan, "ci": None,
           "p_improvement": math.nan, "p_improvement_ci": None}
    if a.size == 0 or b.size == 0:
        return out
    effect = _effect(kind)
    out["effect"] = float(effect(a, b))
    out["p_improvement"] = float(metrics.probability_of_improvement(a[:, None], b[:, None]))
    if max(a.size, b.size) < 2:
        return out
    with _seeded(seed):
        bs = library.StratifiedIndependentBootstrap(a[:, None], b[:, None])
        draws = np.array([(effect(x[:, 0], y[:, 0]), probability_of_improvement(x[:, 0], y[:, 0]))
                          for (x, y), _ in bs.bootstrap(reps)])
    out["ci"] = _percentile_ci(draws[:, 0])
    out["p_improvement_ci"] = _percentile_ci(draws[:, 1])
    return out


def probability_of_improvement(a, b) -> float:
    """P(A > B) + P(A = B) / 2 over all pairs: rliable's probability_of_improvement for one
    task (its Mann-Whitney U / (n_a n_b)), in numpy for the bootstrap's thousands of calls."""
    a, b = np.asarray(a, np.float64)[:, None], np.asarray(b, np.float64)[None, :]
    return float(np.mean((a > b) + 0.5 * (a == b)))


def _percentile_ci(draws):
    """The percentile CI of bootstrap draws; None when over 5 % of them are undefined (NaN)."""
    ok = np.isfinite(draws)
    if ok.mean() < 0.95:
        return None
    tail = 100 * (1 - CONFIDENCE) / 2
    return [float(np.percentile(draws[ok], tail)), float(np.percentile(draws[ok], 100 - tail))]


def paired(a, b, reps: int = REPS, seed: int = SEED) -> dict:
    """Mean of the paired differences a - b: (n,) or (n, strata) arrays of the same shape
    (rows = the paired units, e.g. evaluation seeds; strata = e.g. agents, each resampled on
    its own rows). {"effect", "ci", "n" (rows), "strata"}; rows with a NaN are dropped."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired samples need one shape, got {a.shape} and {b.shape}")
    d = (a - b).reshape(a.shape[0], -1) if a.size else np.zeros((0, 1))
    d = d[np.all(np.isfinite(d), axis=1)]
    out = {"effect": float(d.mean()) if d.size else math.nan, "ci": None, "n": int(d.shape[0]),
           "strata": int(d.shape[1])}
    if d.shape[0] < 2:
        return out
    with _seeded(seed):
        _, ci = library.get_interval_estimates({"d": d}, lambda x: np.array([np.mean(x)]),
                                               reps=reps, confidence_interval_size=CONFIDENCE)
    out["ci"] = _ci(ci["d"])
    return out


def curve_band(values, reps: int = REPS, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """(mean (C,), ci (2, C)) over the seeds (rows) of a (S, C) curve array, the seeds resampled
    per point (rliable's StratifiedBootstrap, points = strata). NaN points (no episode ended
    there) are left out of the means, and a resample of NaNs only out of the percentiles; with
    one seed the band is the curve."""
    v = np.asarray(values, np.float64)
    with _quiet_nan_mean():
        mean = np.nanmean(v, axis=0)
        if v.shape[0] < 2:
            return mean, np.stack([mean, mean])
        with _seeded(seed):
            draws = np.stack([np.nanmean(x, axis=0)
                              for (x,), _ in library.StratifiedBootstrap(v).bootstrap(reps)])
        tail = 100 * (1 - CONFIDENCE) / 2
        return mean, np.nanpercentile(draws, [tail, 100 - tail], axis=0)


@contextlib.contextmanager
def _quiet_nan_mean():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def performance_profile(scores: dict, taus, reps: int = REPS, seed: int = SEED) -> dict:
    """rliable's performance profile (score distribution): per name, the fraction of its
    (run, task) scores above each tau, with 95 % CIs (runs resampled per task).
    scores: {name: (runs, tasks) array}; returns {name: {"profile" (K,), "ci" (2, K)}}."""
    taus = np.asarray(taus, np.float64)
    with _seeded(seed):
        profiles, cis = library.create_performance_profile(
            {k: np.asarray(v, np.float64) for k, v in scores.items()}, taus, reps=reps)
    return {k: {"profile": np.asarray(profiles[k]), "ci": np.asarray(cis[k])} for k in profiles}


def rank_correlation(x, y, reps: int = REPS, seed: int = SEED) -> dict:
    """Spearman's rho of paired (x, y) with a bootstrap CI (pairs resampled together);
    {"effect", "ci", "n"}; no CI below 4 pairs or where resamples are constant."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    rho = lambda u, v: spearmanr(u, v).statistic if np.ptp(u) > 0 and np.ptp(v) > 0 else np.nan
    out = {"effect": float(rho(x, y)) if x.size >= 2 else math.nan, "ci": None, "n": int(x.size)}
    if x.size < 4:
        return out
    bs = IIDBootstrap(x, y, seed=seed)
    with _quiet_nan_mean():
        draws = np.array([rho(u, v) for (u, v), _ in bs.bootstrap(reps)])
    out["ci"] = _percentile_ci(draws)
    return out


def verdict(ci, direction: str = "greater", null: float = 0.0) -> str:
    """holds / does not hold / inconclusive for a claimed `direction` ("greater" / "less")
    of an effect against `null`, from its CI (the module docstring's rule)."""
    if direction not in ("greater", "less"):
        raise ValueError(f"direction must be 'greater' or 'less', got {direction!r}")
    if ci is None or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in ci):
        return INCONCLUSIVE
    lo, hi = ci
    sign = 1.0 if direction == "greater" else -1.0
    if sign * (lo - null) > 0 and sign * (hi - null) > 0:
        return HOLDS
    if sign * (lo - null) < 0 and sign * (hi - null) < 0:
        return FAILS
    return INCONCLUSIVE


def all_of(verdicts: list[str]) -> str:
    """A claim made of several comparisons (A beats each of B, C, ...): holds when every one
    holds, does not hold when any one does not, else inconclusive."""
    if not verdicts:
        return INCONCLUSIVE
    if any(v == FAILS for v in verdicts):
        return FAILS
    return HOLDS if all(v == HOLDS for v in verdicts) else INCONCLUSIVE


__all__ = ["interval", "iqm", "compare", "paired", "curve_band", "performance_profile",
           "rank_correlation", "verdict",
           "all_of", "HOLDS", "FAILS", "INCONCLUSIVE", "NOT_RUN", "CONFIDENCE", "REPS"]
