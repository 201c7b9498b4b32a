"""The study's report: DIR/report.md and the same as a self-contained DIR/report.html.

Both are rendered from one list of blocks (headings, paragraphs, tables, images): the HTML
embeds the PNGs (base64) so it can be mailed as one file. A small renderer for the report's
own four block kinds, rather than a Markdown library, because nothing else needs one.
"""
from __future__ import annotations

import base64
import html
import math
import pathlib

import numpy as np

from eval.figures import save_figure
from eval.perturbation import LABELS as RULES
from eval.study import stats, verdict
from eval.study.core import LABELS, seeds_text
from eval.study.curves import efficiency, efficiency_ci
from eval.study.design_report import design_blocks, fmt as _f, layout_blocks
from gtrl_common.atomic import write_atomic


def _p_text(c: dict) -> str:
    p, ci = c.get("p_improvement"), c.get("p_improvement_ci")
    if p is None or not math.isfinite(p):
        return "–"
    return f"{p:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def _pct(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:+.0f} %"


def _ci(x: dict, digits: int = 3) -> str:
    """'0.512 [0.400, 0.610]' of a stats.interval result."""
    if not x or x.get("value") is None or not math.isfinite(x["value"]):
        return "–"
    ci = x.get("ci")
    return f"{x['value']:.{digits}f}" + (f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "")


def machine_line(m: dict) -> str:
    """The machine of a study's meta by its hardware: "2-core AMD EPYC (Zen 4), no GPU" or
    "NVIDIA H200 (16-core AMD EPYC (Zen 4) host)"; studies written before `cpu_model` was
    recorded keep their platform words."""
    cpu = m.get("cpu_model") or m.get("cpu", "unknown CPU")
    platform_, _, kind = m.get("device", "").partition(": ")
    if platform_ == "cpu":
        return f"{m.get('cpu_count')}-core {cpu}, no GPU"
    count = m.get("devices", 1)
    gpus = f"{count} × {kind}" if count and count > 1 else kind or platform_
    return f"{gpus} ({m.get('cpu_count')}-core {cpu} host)"


def _verdict_blocks(results: dict, folder, world: str) -> list:
    header, rows = verdict.table(verdict.claims(results, folder, world))
    return [("h", "Verdict: the paper's claims at this scale"), ("p", verdict.RULE),
            ("table", header, rows)]


def blocks(results: dict, meta: dict, scale, folder=None) -> list:
    """The report as [("h", text) | ("p", text) | ("table", header, rows) | ("img", path, alt)].
    `folder`: the study folder (the verdicts read the per-agent evaluations kept there)."""
    changed = meta.get("overrides") or {}
    b = [("h", f"GTRL study — {meta['scale']} scale{' (changed sizes)' if changed else ''}, "
               f"world {meta['world']}"),
         ("p", f"Command: `{meta['command']}`; commit {meta['commit']}; machine: "
               f"{machine_line(meta['machine'])}, jax {meta['machine']['jax']}. Every number here is "
               f"this scale's ({seeds_text(scale)}; {scale.total_steps} env steps per agent); "
               f"the paper's are beside them for comparison, not as claims of this scale."),
         *_verdict_blocks(results, folder, meta["world"]),
         ("table", ["stage", "wall time"], [[s, _stage_time(s, r)] for s, r in results.items()])]
    if changed:
        b.insert(2, ("p", f"This study changes the {meta['scale']} scale's sizes: "
                          + ", ".join(f"{k} = {v!r}" for k, v in changed.items())
                          + f". Its numbers are those of these sizes, not of the {meta['scale']} "
                            f"scale as shipped."))
    if "methods" in results:
        r = results["methods"]
        t = r["table"]

        def per_seed(v, key):
            return stats.interval(v[key]) if key in v else {}

        def iqm(v, key):
            return stats.interval(v[key], "iqm") if key in v else {}

        b += [("h", "1. Methods: learning curves"), ("img", "methods/learning_curves.png", "curves"),
              ("p", "AUC success: the mean success over the run (seed-mean curve); per seed, "
                    "the mean and the interquartile mean (IQM) over seeds with 95 % bootstrap "
                    "CIs; final success: the last tenth of each seed's chunks."),
              ("table", ["method", "seeds", "AUC success", "AUC mean [CI] over seeds",
                         "AUC IQM [CI]", "final success [CI]", "steps to 50 %", "steps to 80 %",
                         "final return"],
               [[LABELS[k], v.get("seeds", "–"), _f(v["auc_success"]),
                 _ci(per_seed(v, "auc_per_seed")), _ci(iqm(v, "auc_per_seed")),
                 _ci(per_seed(v, "final_success_per_seed")), _f(v["steps_to_50"]),
                 _f(v["steps_to_80"]), _f(v["final_return"], 1)] for k, v in t.items()])]
        rows = []
        for a, c, paper in (("got_sac", "vit_sac", "+129 %"), ("got_sac", "convnet_sac", "+86 %"),
                            ("gtrl", "got_sac", "(faster, no number)")):
            if "auc_per_seed" in t[a] and "auc_per_seed" in t[c]:
                e = efficiency_ci(t[a], t[c])
                rows.append([f"{LABELS[a]} vs {LABELS[c]}", _pct(e["effect"]) + (
                    f" [{e['ci'][0]:+.0f}, {e['ci'][1]:+.0f}]" if e["ci"] else " (no CI)"),
                    _p_text(e), paper])
            else:
                rows.append([f"{LABELS[a]} vs {LABELS[c]}",
                             _pct(efficiency(t[a], t[c])), "–", paper])
        b.append(("table", ["training efficiency (AUC ratio − 1)", "ours [95 % CI]",
                            "P(A > B) over seeds [CI]", "paper"], rows))
    b += design_blocks(meta) + layout_blocks(results.get("methods", {}))
    if "boxplot" in results:
        r = results["boxplot"]
        b += [("h", "2. Success on the fixed evaluation set"),
              ("img", "boxplot/success_boxplot.png", "boxplot"),
              ("table", ["policy", "success", "collision", "time-out", "path m (successes)",
                         "time s (successes)"],
               [[LABELS.get(k, k), _f(v["success"]), _f(v["collision"]), _f(v["timeout"]),
                 _f(v["path_length"], 2), _f(v["time_s"], 1)] for k, v in r["table"].items()])]
        if folder is not None and (pathlib.Path(folder) / PROFILE).is_file():
            b.append(("img", PROFILE, "performance profile"))
        values = {k: verdict.agent_success(folder, "boxplot", k, meta["world"]) for k in r["table"]}
        if values.get("gtrl"):
            rows = []
            for k, v in values.items():
                if k == "gtrl" or v is None:
                    continue
                c = stats.compare(values["gtrl"], v)
                rows.append([LABELS.get(k, k), len(v), _ci(stats.interval(v)),
                             verdict.fmt(c["effect"], c["ci"]), _p_text(c)])
            b += [("p", f"Per agent (each agent's success over the whole set; "
                        f"GTRL {_ci(stats.interval(values['gtrl']))} over "
                        f"{len(values['gtrl'])} agents), GTRL minus each policy:"),
                  ("table", ["policy", "agents", "success [95 % CI]", "GTRL − policy [CI]",
                             "P(GTRL > policy) [CI]"], rows)]
    if "attention" in results:
        r = results["attention"]
        b += [("h", "3. Attention"), ("p", r["definition"])]
        for name, m in r["models"].items():
            if m.get("scenes"):
                b.append(("img", f"attention/attention_{name}.png", f"attention {name}"))
        rows = []
        for name, m in r["models"].items():
            if "gini_per_episode" in m and name in r["paper"]["gini"]:
                rows.append([LABELS[name], " / ".join(_f(x) for x in m["gini_per_episode"]),
                             " / ".join(_f(x) for x in r["paper"]["gini"][name]),
                             " / ".join(_f(x) for x in m["shannon_per_episode"]),
                             " / ".join(_f(x) for x in r["paper"]["shannon"][name])])
        b.append(("table", ["model", "Gini (ours, agent 0, per episode)", "Gini (paper)",
                            "Shannon-Wiener (ours)", "Shannon-Wiener (paper)"], rows))
        rows = []
        for name, m in r["models"].items():
            if "summary" not in m:
                continue
            s_ = m["summary"]
            heads = [m_["gini_per_head"] for m_ in m["per_agent"]]
            per_head = " / ".join(_f(sum(h[i] for h in heads) / len(heads), 2)
                                  for i in range(len(heads[0])))
            rows.append([LABELS[name], m["agents"], _ci(s_["gini_map"]), per_head,
                         _ci(s_["gini_head_mean"]), _ci(s_["shannon_map"]),
                         _ci(s_["shannon_head_mean"]), _ci(s_["tv_mirrored"]),
                         _ci(s_["tv_swapped"])])
        if rows:
            b += [("p", "Per agent (mean over its episodes' frames), mean over agents [95 % CI]. "
                        "Goal sensitivity: TV distance of the head-averaged readout map when the "
                        "goal is mirrored / swapped with the image held fixed."),
                  ("table", ["model", "agents", "Gini (map)", "Gini per head", "Gini (head mean)",
                             "Shannon (map)", "Shannon (head mean)", "TV goal mirrored",
                             "TV goal swapped"], rows)]
            for name in r["models"]:
                if "summary" in r["models"][name]:
                    b.append(("img", f"attention/goal_swap_{name}.png",
                              f"{name}: one frame under its own, the mirrored and a swapped goal"))
    if "perturbation" in results:
        r = results["perturbation"]
        b.append(("h", "4. Attention perturbation"))
        if "policies" in r:
            for name, res in r["policies"].items():
                fire = res["attention"]
                b += [("img", f"perturbation/perturbation_boxplot_{name}.png",
                       f"perturbation {name}"),
                      ("p", f"{LABELS[name]}, {res['agents']} agent(s), {res['num_seeds']} seeds × "
                            f"{res['episodes_per_seed']} episodes from seed {res['seed_offset']}. "
                            f"On its unperturbed episodes the 0.995 rule fires on "
                            f"{fire['latent_rows_above']} of {fire['latent_rows']} rows that reach "
                            f"the latent ({fire['latent_fraction_above']:.2%}; all rows "
                            f"{fire['fraction_above']:.2%}); largest weight "
                            f"{_f(fire['max_weight'])}; the readout row's largest weight averages "
                            f"{_f(fire['readout_top1_mean'])} (the relative rule cuts it to 10 % "
                            f"in every frame)."),
                      ("table", ["rule", "success (mean over seeds)", "drop vs normal [95 % CI]",
                                 "same outcomes as normal"],
                       [[RULES.get(k, k), _f(v["summary"]["success"]["mean"]),
                         verdict.fmt(v["drop"]["effect"], v["drop"]["ci"]) if k != "none" else "–",
                         "yes" if v["same_outcomes_as_none"] else "no"]
                        for k, v in res["modes"].items()])]
        else:                       # a result of the one-agent stage
            b.append(("table", ["perturbation", "success (mean over seeds)"],
                      [[k, _f(v["summary"]["success"]["mean"])]
                       for k, v in r.get("modes", {}).items()]))
        b.append(("p", f"Paper: GoT-SAC's success fell to {r['paper']['scale_success']:.1%} with "
                       f"the 10 % rule."))
    if "complexity" in results:
        r = results["complexity"]
        rows = [[LABELS[k], _f(v["macs_actor"] / 1e6, 2) + (
                    f" ({v['macs_actor_all_tokens'] / 1e6:.2f} all tokens)"
                    if "macs_actor_all_tokens" in v else ""), _f(v["xla_flops_actor"] / 1e6, 2),
                 _f(v["params_actor"] / 1e6, 3), _f(v["inference_ms_jax"], 3),
                 _f(v["inference_ms_numpy"], 3), _f(v["train_hours_per_100k_steps"], 3)]
                for k, v in r["models"].items()]
        rows += [[f"{LABELS[k]} (paper)", "–", _f(v["mflops"], 1) + " (MACs)", _f(v["mparams"], 2),
                  _f(v["inference_ms"], 2), "–", _f(v["train_h"], 2)] for k, v in r["paper"].items()]
        b += [("h", "5. Complexity"),
              ("p", f"Measured on {r['device']} (JAX, batch 1) and {r['cpu']} (numpy runtime); "
                    f"training time from the methods stage's runs (compile included; several "
                    f"seeds trained together"
                    + (f"; {r['methods_trained_at_once']} methods shared the device at once, so "
                       f"each one's wall time is longer than alone"
                       if r.get("methods_trained_at_once", 1) > 1 else "")
                    + f"). Paper: {r['paper_machine']}."),
              ("table", ["model", "MACs (M)", "XLA FLOPs (M)", "params (M)", "JAX ms",
                         "numpy ms", "train h / 100 k steps"], rows)]
    if "ablation" in results:
        r = results["ablation"]
        b += [("h", "6. Heads x blocks ablation (GTRL)"), ("img", "ablation/ablation_curves.png",
                                                            "ablation"),
              ("table", ["heads", "blocks", "AUC success", "final success", "params (M)", "MACs (M)"],
               [[v["heads"], v["blocks"], _f(v["auc_success"]), _f(v["final_success"]),
                 _f(v["params_actor"] / 1e6, 3), _f(v["macs_actor"] / 1e6, 2)]
                for v in r["table"].values()]),
              ("p", f"Fastest (AUC) here: {r['fastest']}; paper: {r['paper_fastest']} converged "
                    f"fastest and 2 blocks x 4 heads was its chosen trade-off. "
                    f"{r['table'][next(iter(r['table']))].get('seeds', '?')} seed(s) per "
                    f"combination: the ranking of single runs has no CI; the verdict tests the "
                    f"trend (Spearman ρ of AUC against heads × blocks).")]
    if "generalisation" in results:
        r = results["generalisation"]
        lab = results.get("boxplot", {}).get("table", {})
        worlds = list(r["table"])
        names = list(dict.fromkeys(n for t in r["table"].values() for n in t))   # all, in order
        b += [("h", "7. Generalisation (trained in the lab, unchanged)"),
              ("table", ["policy", f"{r['trained_in']} (boxplot set)", *worlds],
               [[LABELS.get(n, n), _f(lab.get(n, {}).get("success")),
                 *[_general_cell(folder, results, w, n) for w in worlds]] for n in names]),
              ("p", f"Success rates; {r['seeds']} seeds x {r['episodes']} episodes per world; "
                    f"[95 % CI] over the agents where their evaluations are kept.")]
    if "loop" in results:
        r = results["loop"]
        b += [("h", "8. Four-goal loop in the office"), ("img", "loop/loop_trajectories.png", "loop"),
              ("p", r["table_markdown"])]
    return b


def _general_cell(folder, results: dict, world: str, name: str) -> str:
    """A generalisation success: the mean over agents [95 % CI] where the per-agent
    evaluations are kept (the boxplot's for its own set), else the stage's mean."""
    r, sc = results["generalisation"], None
    for stage in ("generalisation", "boxplot"):
        values = verdict.agent_success(folder, stage, name, world)
        if values is not None and len(values) > 1:
            sc = stats.interval(values)
            break
    return _ci(sc) if sc else _f(r["table"][world].get(name, {}).get("success"))


def _markdown(blocks_: list) -> str:
    out = []
    for kind, *rest in blocks_:
        if kind == "h":
            out.append(("# " if not out else "## ") + rest[0])
        elif kind == "p":
            out.append(rest[0])
        elif kind == "img":
            out.append(f"![{rest[1]}]({rest[0]})")
        elif kind == "table":
            header, rows = rest
            out.append("| " + " | ".join(map(str, header)) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
        out.append("")
    return "\n".join(out)


def _html(blocks_: list, root) -> str:
    parts = ["<!doctype html><meta charset='utf-8'><title>GTRL study</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px}"
             "img{max-width:100%}pre{white-space:pre-wrap}</style>"]
    for kind, *rest in blocks_:
        if kind == "h":
            parts.append(f"<h2>{html.escape(rest[0])}</h2>")
        elif kind == "p":
            text = rest[0]
            parts.append(f"<pre>{html.escape(text)}</pre>" if "|" in text else
                         f"<p>{html.escape(text)}</p>")
        elif kind == "img":
            path = root / rest[0]
            if path.is_file():
                data = base64.b64encode(path.read_bytes()).decode()
                parts.append(f"<img alt='{html.escape(rest[1])}' src='data:image/png;base64,{data}'>")
        elif kind == "table":
            header, rows = rest
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
                         + "</tr>" + "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>"
                                                              for c in row) + "</tr>" for row in rows)
                         + "</table>")
    return "\n".join(parts)


PROFILE = "boxplot/performance_profile.png"


def performance_profile_figure(folder, world: str, names) -> bool:
    """rliable's performance profile of the boxplot's policies (the fraction of (agent,
    evaluation seed) success rates above each tau, 95 % CI bands) into DIR/PROFILE, from the
    boxplot's kept per-agent evaluations; False when there are none."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    scores = {n: verdict.agent_seed_success(folder, "boxplot", n, world) for n in names}
    scores = {n: np.asarray(v, float) for n, v in scores.items() if v}
    if not scores:
        return False
    taus = np.linspace(0, 1, 41)
    profiles = stats.performance_profile(scores, taus)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, (name, p) in enumerate(profiles.items()):
        ax.plot(taus, p["profile"], color=f"C{i}", label=LABELS.get(name, name))
        ax.fill_between(taus, p["ci"][0], p["ci"][1], color=f"C{i}", alpha=0.2)
    ax.set_xlabel("success rate τ (per agent and evaluation seed)")
    ax.set_ylabel("fraction of runs with success > τ")
    ax.set_title("performance profile (rliable), 95 % bootstrap CI bands", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, pathlib.Path(folder) / PROFILE)
    plt.close(fig)
    return True


def _stage_time(stage: str, result: dict) -> str:
    """A stage's wall time; for `methods` also its runs' training time (summed over runs, each
    over all its pieces), which a resumed or re-run stage's own wall time leaves out."""
    text = f"{result.get('wall_s', math.nan):.0f} s"
    runs = [r for layout in result.get("by_layout", {}).values() for r in layout.values()]
    if stage == "methods" and runs and all("train_wall_s" in r for r in runs):
        hours = sum(r["train_wall_s"] for r in runs) / 3600
        text += f" (its {len(runs)} training runs: {hours:.1f} h, summed over the runs)"
    return text


def write_report(study, results: dict, meta: dict):
    """Write report.md and report.html into the study folder (with the performance profile
    figure); returns the .md path."""
    if "boxplot" in results:
        performance_profile_figure(study.out, meta["world"], list(results["boxplot"]["table"]))
    b = blocks(results, meta, study.scale, study.out)
    md, page = _markdown(b), _html(b, study.out)
    write_atomic(study.out / "report.md", lambda f: f.write(md.encode()))
    write_atomic(study.out / "report.html", lambda f: f.write(page.encode()))
    return study.out / "report.md"
