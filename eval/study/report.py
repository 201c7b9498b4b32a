"""The study's report: DIR/report.md and the same as a self-contained DIR/report.html.

Both are rendered from one list of blocks (headings, paragraphs, tables, images): the HTML
embeds the PNGs (base64) so it can be mailed as one file. A small renderer for the report's
own four block kinds, rather than a Markdown library, because nothing else needs one.
"""
from __future__ import annotations

import base64
import html
import math

from eval.study.core import LABELS


def _f(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def _pct(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:+.0f} %"


def blocks(results: dict, meta: dict, scale) -> list:
    """The report as [("h", text) | ("p", text) | ("table", header, rows) | ("img", path, alt)]."""
    changed = meta.get("overrides") or {}
    b = [("h", f"GTRL study — {meta['scale']} scale{' (changed sizes)' if changed else ''}, "
               f"world {meta['world']}"),
         ("p", f"Command: `{meta['command']}`; commit {meta['commit']}; machine: "
               f"{meta['machine']['device']} ({meta['machine']['cpu_count']} CPU cores, "
               f"{meta['machine']['cpu']}), jax {meta['machine']['jax']}. Every number here is "
               f"this scale's ({scale.seeds} seeds x {scale.total_steps} env steps per method); "
               f"the paper's are beside them for comparison, not as claims of this scale."),
         ("table", ["stage", "wall time"], [[s, f"{r.get('wall_s', math.nan):.0f} s"]
                                            for s, r in results.items()])]
    if changed:
        b.insert(2, ("p", f"This study changes the {meta['scale']} scale's sizes: "
                          + ", ".join(f"{k} = {v!r}" for k, v in changed.items())
                          + f". Its numbers are those of these sizes, not of the {meta['scale']} "
                            f"scale as shipped."))
    if "methods" in results:
        r = results["methods"]
        b += [("h", "1. Methods: learning curves"), ("img", "methods/learning_curves.png", "curves"),
              ("table", ["method", "AUC success", "steps to 50 %", "steps to 80 %", "final success",
                         "final return"],
               [[LABELS[k], _f(v["auc_success"]), _f(v["steps_to_50"]), _f(v["steps_to_80"]),
                 _f(v["final_success"]), _f(v["final_return"], 1)] for k, v in r["table"].items()]),
              ("table", ["training efficiency (AUC ratio − 1)", "ours", "paper"],
               [["GoT-SAC vs ViT-SAC", _pct(r["efficiency"]["got_vs_vit_pct"]), "+129 %"],
                ["GoT-SAC vs ConvNet-SAC", _pct(r["efficiency"]["got_vs_convnet_pct"]), "+86 %"],
                ["GTRL vs GoT-SAC", _pct(r["efficiency"]["gtrl_vs_got_pct"]), "(faster, no number)"]])]
    from eval.study.design_report import design_blocks, layout_blocks
    b += design_blocks(meta) + layout_blocks(results.get("methods", {}))
    if "boxplot" in results:
        r = results["boxplot"]
        b += [("h", "2. Success on the fixed evaluation set"),
              ("img", "boxplot/success_boxplot.png", "boxplot"),
              ("table", ["policy", "success", "collision", "time-out", "path m (successes)",
                         "time s (successes)"],
               [[LABELS.get(k, k), _f(v["success"]), _f(v["collision"]), _f(v["timeout"]),
                 _f(v["path_length"], 2), _f(v["time_s"], 1)] for k, v in r["table"].items()])]
    if "attention" in results:
        r = results["attention"]
        b += [("h", "3. Attention"), ("p", r["definition"])]
        for name, m in r["models"].items():
            if "scenes" in m:
                b.append(("img", f"attention/attention_{name}.png", f"attention {name}"))
        rows = []
        for name, m in r["models"].items():
            if "gini_per_episode" in m:
                rows.append([LABELS[name], " / ".join(_f(x) for x in m["gini_per_episode"]),
                             " / ".join(_f(x) for x in r["paper"]["gini"][name]),
                             " / ".join(_f(x) for x in m["shannon_per_episode"]),
                             " / ".join(_f(x) for x in r["paper"]["shannon"][name])])
        b.append(("table", ["model", "Gini (ours, per episode)", "Gini (paper)",
                            "Shannon-Wiener (ours)", "Shannon-Wiener (paper)"], rows))
    if "perturbation" in results:
        r = results["perturbation"]
        b += [("h", "4. Attention perturbation"), ("img", "perturbation/perturbation_boxplot.png",
                                                     "perturbation")]
        b.append(("table", ["perturbation", "success (mean over seeds)"],
                  [[k, _f(v["summary"]["success"]["mean"])] for k, v in r.get("modes", {}).items()]))
        if r.get("threshold_never_reached"):
            b.append(("p", f"No attention weight of the trained GoT-SAC exceeded "
                           f"{r.get('threshold', 0.995)} (max {_f(r.get('attention', {}).get('max_weight'))}): the paper's "
                           f"rule changes nothing here, so the relative rule (the strongest weight "
                           f"of each row scaled to 10 %) is reported separately."))
        b.append(("p", f"Paper: success fell to {r['paper']['scale_success']:.1%} with the 10 % rule."))
    if "complexity" in results:
        r = results["complexity"]
        rows = [[LABELS[k], _f(v["macs_actor"] / 1e6, 2), _f(v["xla_flops_actor"] / 1e6, 2),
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
                    f"fastest and 2 blocks x 4 heads was its chosen trade-off.")]
    if "generalisation" in results:
        r = results["generalisation"]
        lab = results.get("boxplot", {}).get("table", {})
        worlds = list(r["table"])
        names = list(dict.fromkeys(n for t in r["table"].values() for n in t))   # all, in order
        b += [("h", "7. Generalisation (trained in the lab, unchanged)"),
              ("table", ["policy", f"{r['trained_in']} (boxplot set)", *worlds],
               [[LABELS.get(n, n), _f(lab.get(n, {}).get("success")),
                 *[_f(r["table"][w].get(n, {}).get("success")) for w in worlds]] for n in names]),
              ("p", f"Success rates; {r['seeds']} seeds x {r['episodes']} episodes per world.")]
    if "loop" in results:
        r = results["loop"]
        b += [("h", "8. Four-goal loop in the office"), ("img", "loop/loop_trajectories.png", "loop"),
              ("p", r["table_markdown"])]
    return b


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


def write_report(study, results: dict, meta: dict):
    """Write report.md and report.html into the study folder; returns the .md path."""
    from gtrl_common.atomic import write_atomic
    b = blocks(results, meta, study.scale)
    md, page = _markdown(b), _html(b, study.out)
    write_atomic(study.out / "report.md", lambda f: f.write(md.encode()))
    write_atomic(study.out / "report.html", lambda f: f.write(page.encode()))
    return study.out / "report.md"
