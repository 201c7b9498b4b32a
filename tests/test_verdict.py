"""The study's statistics (eval/study/stats.py, rliable) and its verdict table
(eval/study/verdict.py): the rule on made-up curves with known answers (a clear win, a clear
loss, overlapping curves), hand-checked estimates, and a table from whatever stages exist."""
import json
import math

import numpy as np
import pytest

from eval.study import curves, stats, verdict
from eval.study.report import blocks


def seed_curves(levels, seeds=5, chunks=20, noise=0.02, seed=0):
    """Made-up training curves: per seed a ramp from 0 to `levels[s]` over the run, plus noise."""
    rng = np.random.default_rng(seed)
    steps = np.arange(1, chunks + 1) * 1000
    ramp = np.linspace(0, 1, chunks)
    success = np.clip(np.asarray(levels, float)[:seeds, None] * ramp + noise * rng.normal(
        size=(seeds, chunks)), 0, 1)
    return {"env_steps": steps, "episodes": np.cumsum(np.ones((seeds, chunks)), 1),
            "success": success, "return": success * 10}


def methods_result(got, vit, convnet=(0.3,) * 5, gtrl=(0.9,) * 5, **kw):
    table = {n: curves.summary(seed_curves(v, seed=i, **kw))
             for i, (n, v) in enumerate((("got_sac", got), ("vit_sac", vit),
                                         ("convnet_sac", convnet), ("gtrl", gtrl)))}
    return {"methods": {"table": table}}


def row(rows, start):
    return next(r for r in rows if r["claim"].startswith(start))


# ---------- the rule ----------

def test_verdict_rule():
    assert stats.verdict([0.1, 0.5]) == stats.HOLDS
    assert stats.verdict([-0.5, -0.1]) == stats.FAILS
    assert stats.verdict([-0.1, 0.5]) == stats.INCONCLUSIVE
    assert stats.verdict([0.0, 0.5]) == stats.INCONCLUSIVE          # touching 0 is not excluding it
    assert stats.verdict([-0.5, -0.1], "less") == stats.HOLDS
    assert stats.verdict([0.1, 0.5], "less") == stats.FAILS
    assert stats.verdict(None) == stats.INCONCLUSIVE
    assert stats.verdict([float("nan"), 1.0]) == stats.INCONCLUSIVE
    assert stats.verdict([0.2, 0.3], null=0.25) == stats.INCONCLUSIVE
    assert stats.all_of([stats.HOLDS, stats.HOLDS]) == stats.HOLDS
    assert stats.all_of([stats.HOLDS, stats.INCONCLUSIVE]) == stats.INCONCLUSIVE
    assert stats.all_of([stats.HOLDS, stats.FAILS, stats.INCONCLUSIVE]) == stats.FAILS
    with pytest.raises(ValueError):
        stats.verdict([0, 1], "up")


def test_made_up_curves_clear_win_clear_loss_overlap():
    rng = np.random.default_rng(1)
    won = methods_result(got=0.8 + 0.05 * rng.random(5), vit=0.3 + 0.05 * rng.random(5))
    win = verdict.claims(won)
    r = row(win, "GoT-SAC learns faster than ViT-SAC")
    assert r["verdict"] == stats.HOLDS and r["ci"][0] > 0 and r["unit"] == "%"
    t = won["methods"]["table"]          # the seed-mean curves' AUC ratio = the mean AUCs' ratio
    assert r["effect"] == pytest.approx(curves.efficiency(t["got_sac"], t["vit_sac"]))
    assert r["ci"][0] < r["effect"] < r["ci"][1] and r["paper"] == "+129 %"
    loss = verdict.claims(methods_result(got=0.2 + 0.05 * rng.random(5), vit=0.8 + 0.05 * rng.random(5)))
    assert row(loss, "GoT-SAC learns faster than ViT-SAC")["verdict"] == stats.FAILS
    # overlapping: the same spread of final levels for both, interleaved
    overlap = verdict.claims(methods_result(got=[0.3, 0.5, 0.7, 0.9, 0.4],
                                            vit=[0.35, 0.55, 0.75, 0.85, 0.45], noise=0.0))
    r = row(overlap, "GoT-SAC learns faster than ViT-SAC")
    assert r["verdict"] == stats.INCONCLUSIVE and r["ci"][0] < 0 < r["ci"][1]
    # GTRL (0.9) vs GoT-SAC (0.8x): a clear win; GoT-SAC vs ConvNet-SAC (0.3): a clear win
    assert row(win, "GTRL learns faster")["verdict"] == stats.HOLDS
    assert row(win, "GoT-SAC learns faster than ConvNet")["verdict"] == stats.HOLDS


def test_efficiency_ci_is_the_ratio_of_mean_aucs():
    a = curves.summary(seed_curves([0.8] * 4, seeds=4, noise=0))
    b = curves.summary(seed_curves([0.4] * 4, seeds=4, noise=0))
    e = curves.efficiency_ci(a, b)
    assert e["effect"] == pytest.approx(100.0) == pytest.approx(curves.efficiency(a, b))
    assert e["ci"] == pytest.approx([100.0, 100.0])          # no spread: a point
    assert e["p_improvement"] == 1.0
    assert len(a["auc_per_seed"]) == 4 and len(a["final_success_per_seed"]) == 4
    # final success: the last tenth of the chunks (2 of 20), ramp 0.8 * (18/19, 19/19)
    assert a["final_success_per_seed"][0] == pytest.approx(0.8 * (18 / 19 + 1) / 2)


def test_missing_stages_are_not_run_and_the_report_starts_with_the_table():
    rows = verdict.claims({})
    assert {r["verdict"] for r in rows} == {stats.NOT_RUN}
    assert len(rows) >= 10
    meta = {"scale": "smoke", "world": "lab", "command": "gtrl study", "commit": "x",
            "machine": {"device": "cpu", "cpu_count": 2, "cpu": "x86", "jax": "0.10"}}

    class Scale:
        seeds, total_steps = 2, 200

        def seeds_of(self, name):
            return self.seeds

    b = blocks(methods_result(got=[0.8] * 5, vit=[0.3] * 5), meta, Scale())
    headings = [x[1] for x in b if x[0] == "h"]
    assert headings[1].startswith("Verdict")          # right after the title
    table = next(x for x in b if x[0] == "table" and x[1][0] == "claim")
    verdicts = {r[0]: r[3] for r in table[2]}
    assert verdicts["GoT-SAC learns faster than ViT-SAC"] == "**holds**"
    assert verdicts["GTRL has the best final success (fixed evaluation set)"] == "**not run**"


# ---------- estimates by hand ----------

def test_interval_and_compare_by_hand():
    x = stats.interval([0.2, 0.4])
    assert x["value"] == pytest.approx(0.3)
    # two values: the resampled means are 0.2, 0.3, 0.4 with p 1/4, 1/2, 1/4: the CI is the range
    assert x["ci"] == pytest.approx([0.2, 0.4])
    assert stats.interval([0.5])["ci"] is None
    assert stats.interval([1, 2, 3, 4, 100], "iqm")["value"] == pytest.approx(3.0)   # 25 % trimmed
    c = stats.compare([0.6, 0.7, 0.8], [0.1, 0.2, 0.3])
    assert c["effect"] == pytest.approx(0.5) and c["p_improvement"] == 1.0
    assert 0.3 <= c["ci"][0] < 0.5 < c["ci"][1] <= 0.7
    assert stats.compare([0.5], [0.4])["ci"] is None                      # one value a side
    assert stats.compare([0.5, 0.7], [0.4])["ci"] == pytest.approx([0.1, 0.3])   # B a constant
    assert stats.compare([1, 2], [0, 0], kind="ratio")["effect"] is not None
    assert stats.compare([0.1, 0.2, 0.3], [0.2, 0.3, 0.4]) == stats.compare([0.1, 0.2, 0.3],
                                                                           [0.2, 0.3, 0.4])


def test_probability_of_improvement_is_rlibles():
    from rliable import metrics
    rng = np.random.default_rng(2)
    a, b = rng.integers(0, 4, 7) / 4, rng.integers(0, 4, 5) / 4          # with ties
    want = metrics.probability_of_improvement(a[:, None], b[:, None])
    assert stats.probability_of_improvement(a, b) == pytest.approx(want)
    assert stats.probability_of_improvement([1, 1], [1, 1]) == 0.5


def test_paired_drop_and_strata():
    none = np.array([[0.8, 0.6], [0.9, 0.7], [0.7, 0.5]])      # 3 evaluation seeds x 2 agents
    cut = none - 0.2
    d = stats.paired(none, cut)
    assert d["effect"] == pytest.approx(0.2) and d["ci"] == pytest.approx([0.2, 0.2])
    assert d["n"] == 3 and d["strata"] == 2
    assert stats.verdict(d["ci"]) == stats.HOLDS
    same = stats.paired(none, none)
    assert same["ci"] == [0.0, 0.0] and stats.verdict(same["ci"]) == stats.INCONCLUSIVE
    with pytest.raises(ValueError):
        stats.paired(none, none[:2])


def test_curve_band_contains_the_mean_and_shrinks_with_agreement():
    v = np.array([[0.0, 0.5, 1.0], [0.2, 0.5, 0.6], [0.1, math.nan, 0.8]])
    mean, band = stats.curve_band(v)
    np.testing.assert_allclose(mean, [0.1, 0.5, 0.8])
    assert band.shape == (2, 3) and np.all(band[0] <= mean + 1e-12) and np.all(mean <= band[1] + 1e-12)
    assert band[0, 1] == band[1, 1] == 0.5                  # both seeds agree: no width
    mean, band = stats.curve_band(v[:1])
    np.testing.assert_allclose(band, [v[0], v[0]])


def test_rank_correlation():
    c = stats.rank_correlation([1, 2, 3, 4, 5, 6, 7, 8], [1, 2, 3, 4, 5, 6, 7, 8])
    assert c["effect"] == pytest.approx(1.0) and c["ci"] == pytest.approx([1.0, 1.0])
    assert stats.rank_correlation([1, 2, 3], [3, 2, 1])["ci"] is None       # too few pairs
    assert stats.rank_correlation([1, 2, 3], [3, 2, 1])["effect"] == pytest.approx(-1.0)


# ---------- claims that read per-agent evaluations ----------

def test_best_final_success_reads_per_agent_evaluations(tmp_path):
    box = tmp_path / "boxplot"
    box.mkdir()
    success = {"gtrl": [0.9, 0.92, 0.88], "got_sac": [0.5, 0.6, 0.55], "vit_sac": [0.3, 0.2, 0.25],
               "convnet_sac": [0.6, 0.5, 0.7], "cil": [0.4]}
    for name, values in success.items():
        (box / f"eval_{name}_lab.json").write_text(json.dumps(
            {"agents": [{"summary": {"success": {"mean": v}}} for v in values]}))
    results = {"boxplot": {"table": {}}}
    r = row(verdict.claims(results, tmp_path, "lab"), "GTRL has the best final success")
    assert r["verdict"] == stats.HOLDS
    assert r["effect"] == pytest.approx(0.9 - 0.6)               # vs the strongest rival
    assert "ConvNet-SAC" in r["basis"]
    success["convnet_sac"] = [0.95, 0.97, 0.96]                  # now a rival beats it
    (box / "eval_convnet_sac_lab.json").write_text(json.dumps(
        {"agents": [{"summary": {"success": {"mean": v}}} for v in success["convnet_sac"]]}))
    r = row(verdict.claims(results, tmp_path, "lab"), "GTRL has the best final success")
    assert r["verdict"] == stats.FAILS


def test_perturbation_rows_say_when_the_rule_never_fires():
    fire = {"latent_rows_above": 0, "latent_rows": 100, "latent_fraction_above": 0.0,
            "max_weight": 0.9, "readout_top1_mean": 0.4, "rows_above": 0, "fraction_above": 0.0}
    none = {"summary": {"success": {"mean": 0.6}}, "drop": {}}
    res = {"attention": fire, "modes": {
        "none": none,
        "scale": {"perturbation": {"mode": "scale"}, "summary": {"success": {"mean": 0.6}},
                  "drop": {"effect": 0.0, "ci": [0.0, 0.0], "n": 4, "strata": 2}},
        "readout_top1_scale": {"perturbation": {"mode": "topk"},
                               "summary": {"success": {"mean": 0.3}},
                               "drop": {"effect": 0.3, "ci": [0.2, 0.4], "n": 4, "strata": 2}}}}
    rows = verdict.claims({"perturbation": {"policies": {"got_sac": res}}})
    absolute = row(rows, "cutting the key attention drops success: GoT-SAC, 10% value")
    assert absolute["verdict"] == stats.INCONCLUSIVE and "never fires" in absolute["note"]
    assert absolute["paper"].startswith("GoT-SAC success fell to 62.5")
    relative = row(rows, "cutting the key attention drops success: GoT-SAC, readout top-1")
    assert relative["verdict"] == stats.HOLDS and relative["effect"] == 0.3


def test_best_final_success_without_per_agent_files_pairs_the_evaluation_seeds():
    per_seed = {"gtrl": [0.9, 0.8, 0.85, 0.95], "got_sac": [0.5, 0.4, 0.45, 0.55],
                "vit_sac": [0.3] * 4, "convnet_sac": [0.85, 0.75, 0.8, 0.9], "cil": [0.2] * 4}
    r = row(verdict.claims({"boxplot": {"per_seed_success": per_seed}}), "GTRL has the best")
    # vs ConvNet-SAC the difference is +0.05 on every seed: paired, a point CI that excludes 0
    assert r["verdict"] == stats.HOLDS and r["ci"] == pytest.approx([0.05, 0.05])
    assert "evaluation seeds" in r["basis"]


def test_performance_profile_by_hand():
    scores = {"a": [[0.2, 0.6], [0.4, 0.8]], "b": [[1.0, 1.0], [1.0, 1.0]]}
    p = stats.performance_profile(scores, [0.0, 0.5, 0.9])
    np.testing.assert_allclose(p["a"]["profile"], [1.0, 0.5, 0.0])   # fraction of runs > tau
    np.testing.assert_allclose(p["b"]["profile"], [1.0, 1.0, 1.0])
    assert p["a"]["ci"].shape == (2, 3) and np.all(p["a"]["ci"][0] <= p["a"]["profile"] + 1e-12)
