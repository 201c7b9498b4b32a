"""The verdict table at the top of every study report: each claim of the paper, tested at the
study's scale, marked holds / does not hold / inconclusive (eval/study/stats.py's rule on the
95 % CI of the claim's effect) or "not run" (the stage it needs is missing).

Replicates, by claim (the unit that would change if the experiment were repeated):
- learning speed (methods): the training seeds; per seed the AUC of its success curve;
  effect = the ratio of mean AUCs − 1 (the study's training efficiency, the paper's "+129 %");
- final success (boxplot) and the office (generalisation): the trained agents; per agent its
  success over the whole fixed evaluation set (eval_<policy>_<world>.json); a policy trained
  once (CIL) is one value;
- sparsity (attention): the agents; per agent the mean over its episodes' frames of the
  head-averaged readout map's Gini / Shannon index;
- perturbation: the evaluation seeds, paired (the same episodes with and without the rule),
  the agents as strata (given the trained agents, how sure is the drop);
- heads x blocks: the combinations; Spearman's rho of AUC against heads x blocks;
- the loop: its repetitions (per repetition: all four goals reached or not).
A claim that one policy beats several (best final success, office, loop) holds when it beats
each one, and does not hold when any one beats it (stats.all_of).
"""
from __future__ import annotations

import json
import math
import pathlib

from eval.perturbation import LABELS as RULES
from eval.study import stats
from eval.study.core import LABELS
from eval.study.curves import efficiency_ci
from eval.study.stages import _tag, PAPER

BASELINES = ("got_sac", "vit_sac", "convnet_sac", "cil")     # GTRL's rivals in the paper's boxplot

RULE = ("Verdict rule: each claim's effect is estimated with a 95 % percentile bootstrap CI "
        "(rliable: stratified bootstrap over the replicates named in the table). **holds**: the "
        "CI lies strictly on the claimed side of 0; **does not hold**: strictly on the other "
        "side; **inconclusive**: the CI contains 0 (or there is no CI: a single replicate). A "
        "claim over several rivals holds when it holds against each, and does not hold when it "
        "fails against any. The verdict is about the direction at this scale; the paper's "
        "number is beside it, not tested.")


def _row(claim, paper, verdict, effect=None, ci=None, unit="", basis="", note=""):
    return {"claim": claim, "paper": paper, "verdict": verdict, "effect": effect, "ci": ci,
            "unit": unit, "basis": basis, "note": note}


def _not_run(claim, paper, stage):
    return _row(claim, paper, stats.NOT_RUN, note=f"the {stage} stage has not run")


def fmt(effect, ci, unit: str = "") -> str:
    """'+12.3 % [+1.0, +20.5]' style text of an effect and its CI."""
    if effect is None or not isinstance(effect, (int, float)) or not math.isfinite(effect):
        return "–"
    digits = 0 if unit == "%" else 3
    one = lambda x: f"{x:+.{digits}f}"
    text = one(effect) + (f" {unit}" if unit else "")
    return text + (f" [{one(ci[0])}, {one(ci[1])}]" if ci else " (no CI)")


# ---- claims ------------------------------------------------------------------------------

def _efficiency(results, a, b, claim, paper):
    if "methods" not in results:
        return _not_run(claim, paper, "methods")
    table = results["methods"]["table"]
    if "auc_per_seed" not in table[a] or "auc_per_seed" not in table[b]:
        return _row(claim, paper, stats.INCONCLUSIVE, note="per-seed AUCs not recorded")
    c = efficiency_ci(table[a], table[b])
    note = f"P({LABELS[a]} > {LABELS[b]}) = {_p(c)}"
    if c["ci"] is None and min(c["n"]) >= 1 and max(c["n"]) >= 2:
        note += (f"; no CI: {LABELS[b]}'s resampled mean AUC is 0 in over 5 % of the "
                 f"resamples (the ratio is undefined there)")
    return _row(claim, paper, stats.verdict(c["ci"]), c["effect"], c["ci"], "%",
                f"AUC ratio − 1, {c['n'][0]} vs {c['n'][1]} seeds", note)


def _p(c) -> str:
    p, ci = c.get("p_improvement"), c.get("p_improvement_ci")
    if p is None or not math.isfinite(p):
        return "–"
    return f"{p:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def agent_success(folder, stage: str, name: str, world: str):
    """Per-agent success over the fixed evaluation set from a stage's kept evaluations
    (DIR/<stage>/eval_<name>_<world>.json), or None where it is not there."""
    if folder is None:
        return None
    path = pathlib.Path(folder) / stage / f"eval_{name}_{_tag(world)}.json"
    try:
        return [a["summary"]["success"]["mean"] for a in json.loads(path.read_text())["agents"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def agent_seed_success(folder, stage: str, name: str, world: str):
    """(agents, evaluation seeds) success rates from a stage's kept evaluations, or None."""
    if folder is None:
        return None
    path = pathlib.Path(folder) / stage / f"eval_{name}_{_tag(world)}.json"
    try:
        return [[row["success"] for row in a["per_seed"]]
                for a in json.loads(path.read_text())["agents"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _beats_each(values: dict, champion: str, rivals, claim, paper, basis,
                compare=stats.compare) -> dict:
    """`champion` vs each rival (difference of mean success; `compare`: independent samples,
    or stats.paired for values paired by evaluation seed)."""
    if values.get(champion) is None:
        return _row(claim, paper, stats.INCONCLUSIVE, note=f"no per-agent values of {champion}")
    comps = {r: compare(values[champion], values[r]) for r in rivals
             if values.get(r) is not None}
    if not comps:
        return _row(claim, paper, stats.INCONCLUSIVE, note="no rival evaluated")
    verdicts = {r: stats.verdict(c["ci"]) for r, c in comps.items()}
    closest = min(comps, key=lambda r: comps[r]["effect"])      # the strongest rival
    c = comps[closest]
    note = "; ".join(f"vs {LABELS.get(r, r)}: {fmt(comps[r]['effect'], comps[r]['ci'])} "
                     f"({verdicts[r]})" for r in comps)
    return _row(claim, paper, stats.all_of(list(verdicts.values())), c["effect"], c["ci"], "",
                f"success difference to the strongest rival ({LABELS.get(closest, closest)}); "
                f"{basis}", note)


def _final_success(results, folder, world):
    claim = "GTRL has the best final success (fixed evaluation set)"
    paper = "GTRL best in the boxplot (20 seeds × 50 episodes)"
    if "boxplot" not in results:
        return _not_run(claim, paper, "boxplot")
    values = {n: agent_success(folder, "boxplot", n, world) for n in ("gtrl", *BASELINES)}
    if values["gtrl"] is None and "per_seed_success" in results["boxplot"]:
        # a folder without its per-agent evaluations: the agent means per evaluation seed,
        # paired by seed (the same start / goal sets for every policy)
        per_seed = results["boxplot"]["per_seed_success"]
        return _beats_each({n: per_seed.get(n) for n in ("gtrl", *BASELINES)}, "gtrl",
                           BASELINES, claim, paper, "replicates: evaluation seeds (agent means, "
                           "paired; the per-agent evaluations are not in the folder)",
                           compare=stats.paired)
    return _beats_each(values, "gtrl", BASELINES, claim, paper, "replicates: agents")


def _sparsity(results, index: str):
    greater = index == "gini"
    claim = (f"GoT's attention is sparser than ViT's: "
             f"{'Gini higher' if greater else 'Shannon-Wiener lower'}")
    paper_v = [sum(PAPER[index][m]) / len(PAPER[index][m]) for m in ("got_sac", "vit_sac")]
    paper = f"GoT-SAC {paper_v[0]:.3f} vs ViT-SAC {paper_v[1]:.3f} ({paper_v[0] - paper_v[1]:+.3f})"
    if "attention" not in results:
        return _not_run(claim, paper, "attention")
    models = results["attention"]["models"]
    got, vit = models.get("got_sac", {}), models.get("vit_sac", {})
    if "per_agent" in got and "per_agent" in vit:
        a = [m[f"{index}_map"] for m in got["per_agent"]]
        b = [m[f"{index}_map"] for m in vit["per_agent"]]
        basis = "head-averaged readout map; replicates: agents"
    elif f"{index}_per_episode" in got and f"{index}_per_episode" in vit:
        a, b = got[f"{index}_per_episode"], vit[f"{index}_per_episode"]
        basis = "head-averaged readout map; replicates: episodes of one agent"
    else:
        return _row(claim, paper, stats.INCONCLUSIVE, note="no GoT / ViT attention values")
    c = stats.compare(a, b)
    return _row(claim, paper, stats.verdict(c["ci"], "greater" if greater else "less"),
                c["effect"], c["ci"], "", f"GoT-SAC − ViT-SAC; {basis}",
                f"GoT-SAC {sum(a) / len(a):.3f}, ViT-SAC {sum(b) / len(b):.3f}")


def _perturbation(results):
    paper = "GoT-SAC success fell to 62.5 % (10 % rule)"
    claim = "cutting the key attention drops success"
    if "perturbation" not in results:
        return [_not_run(claim, paper, "perturbation")]
    r = results["perturbation"]
    if "policies" not in r:
        return [_row(claim, paper, stats.INCONCLUSIVE, note="an older perturbation result "
                     "(one agent, no paired drop); run the stage again (--force perturbation)")]
    rows = []
    for name, res in r["policies"].items():
        fire = res["attention"]
        for mode, m in res["modes"].items():
            if mode == "none":
                continue
            drop = m["drop"]
            absolute = m["perturbation"] and m["perturbation"]["mode"] in ("scale", "average")
            note = (f"success {res['modes']['none']['summary']['success']['mean']:.3f} → "
                    f"{m['summary']['success']['mean']:.3f}")
            if absolute:
                note += (f"; the rule fires on {fire['latent_fraction_above']:.2%} of the rows "
                         f"that reach the latent (largest weight {fire['max_weight']:.3f})")
                if fire["latent_rows_above"] == 0:
                    note += ": it never fires, nothing is cut"
            else:
                note += f"; cuts the readout's top weight (mean {fire['readout_top1_mean']:.3f})"
            rows.append(_row(f"{claim}: {LABELS[name]}, {RULES.get(mode, mode)}",
                             paper if mode == "scale" and name == "got_sac" else "lower (no number)"
                             if mode == "average" else "–",
                             stats.verdict(drop["ci"]), drop["effect"], drop["ci"], "",
                             f"success drop, paired over {drop['n']} evaluation seeds × "
                             f"{drop['strata']} agents", note))
    return rows


def _ablation(results):
    claim = "more heads × blocks learn faster (heads × blocks ranking)"
    paper = "success grows with heads and blocks; 8 blocks × 16 heads fastest"
    if "ablation" not in results:
        return _not_run(claim, paper, "ablation")
    table = results["ablation"]["table"]
    size = [v["heads"] * v["blocks"] for v in table.values()]
    aucs = [v["auc_success"] for v in table.values()]
    c = stats.rank_correlation(size, aucs)
    return _row(claim, paper, stats.verdict(c["ci"]), c["effect"], c["ci"], "",
                f"Spearman ρ(AUC, heads × blocks) over {c['n']} combinations",
                f"fastest here: {results['ablation'].get('fastest')}"
                + ("" if c["n"] >= 4 else "; fewer than 4 combinations: no CI"))


def _office(results, folder):
    claim = "GTRL generalises best to the unseen office"
    paper = "GoT-SAC reached all 5 office goals, no collision (real robot)"
    r = results.get("generalisation")
    if r is None:
        return _not_run(claim, paper, "generalisation")
    if "office" not in r["table"]:
        return _row(claim, paper, stats.NOT_RUN, note="the office is not among this scale's "
                    "generalisation worlds")
    values = {n: agent_success(folder, "generalisation", n, "office") for n in ("gtrl", *BASELINES)}
    return _beats_each(values, "gtrl", BASELINES, claim, paper, "office success; replicates: agents")


def _loop(results):
    claim = "GTRL completes the four-goal loop best"
    paper = "GoT-SAC: 100 % on each goal, no engagement"
    if "loop" not in results:
        return _not_run(claim, paper, "loop")
    res = results["loop"]["results"]
    outcomes = {n: [1.0] * v["loop"]["reached"] + [0.0] * (v["loop"]["repetitions"]
                                                          - v["loop"]["reached"])
                for n, v in res.items()}
    rivals = [n for n in res if n != "gtrl"]
    return _beats_each(outcomes, "gtrl", rivals, claim, paper,
                       "loop success (all goals reached); replicates: repetitions")


def _goal_guided(results):
    claim = "GoT's attention follows the goal (TV distance, goal swapped, image fixed)"
    paper = "shown qualitatively (Fig. 6), no number"
    r = results.get("attention", {}).get("models", {})
    if "attention" not in results:
        return _not_run(claim, paper, "attention")
    if "summary" not in r.get("got_sac", {}):
        return _row(claim, paper, stats.INCONCLUSIVE, note="no goal-sensitivity values")
    s = r["got_sac"]["summary"]["tv_swapped"]
    vit = r.get("vit_sac", {}).get("summary", {}).get("tv_swapped", {}).get("value")
    gtrl = r.get("gtrl", {}).get("summary", {}).get("tv_swapped", {}).get("value")
    return _row(claim, paper, "measured (no rule)", s["value"], s["ci"], "",
                "GoT-SAC's mean TV distance; replicates: agents",
                f"0 = the goal does not move the attention, 1 = disjoint maps; GTRL "
                f"{_num(gtrl)}, ViT-SAC {_num(vit)} (its goal joins after the encoder: 0)")


def _num(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.3f}"


def claims(results: dict, folder=None, world: str = "lab") -> list[dict]:
    """The verdict rows of a study's stage results (missing stages: "not run")."""
    return [
        _efficiency(results, "got_sac", "vit_sac", "GoT-SAC learns faster than ViT-SAC",
                    "+129 %"),
        _efficiency(results, "got_sac", "convnet_sac", "GoT-SAC learns faster than ConvNet-SAC",
                    "+86 %"),
        _efficiency(results, "gtrl", "got_sac", "GTRL learns faster than GoT-SAC",
                    "faster (no number)"),
        _final_success(results, folder, world),
        _sparsity(results, "gini"),
        _sparsity(results, "shannon"),
        *_perturbation(results),
        _ablation(results),
        _office(results, folder),
        _loop(results),
        _goal_guided(results),
    ]


def table(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the report's verdict table."""
    header = ["claim", "paper", "measured here [95 % CI]", "verdict", "basis", "note"]
    return header, [[r["claim"], r["paper"], fmt(r["effect"], r["ci"], r["unit"]),
                     f"**{r['verdict']}**", r["basis"], r["note"]] for r in rows]


__all__ = ["claims", "table", "fmt", "agent_success", "agent_seed_success", "RULE"]
