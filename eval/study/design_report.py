"""The report's blocks on what the scale trained (eval/study/design.py: image, patch grid,
blocks, heads, parameter counts, updates per agent, seeds, layouts, goal distances, what was
relaxed) and on the critic layouts (every method's curves summary, updates, final alpha per
layout). Same block kinds as eval/study/report.py."""
from __future__ import annotations

import math

from eval.study.core import LABELS, LAYOUT_LABELS


def fmt(x, digits: int = 3) -> str:
    """A report cell: '–' for no value, floats to `digits` places."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def design_blocks(meta: dict) -> list:
    """The scale's design as report blocks (from results.json's meta["design"])."""
    d = meta.get("design")
    if not d:
        return []
    im, t, g, sac = d["image"], d["transformer"], d["goals"], d["sac"]
    rows = [
        ["image", f"{im['width']}x{im['height']} px, {im['channels']} channel(s) x "
                  f"{im['frames']} frames"],
        ["patch grid", f"{t['grid'][0]}x{t['grid'][1]} ({t['patch_px'][0]}x{t['patch_px'][1]} "
                       f"px patches), {t['tokens']} tokens, goal token at position "
                       f"{t['goal_token_position']}"],
        ["transformer", f"D = {t['dim']}, {t['blocks']} blocks, {t['heads']} heads x "
                        f"{t['head_dim']}, MLP {t['mlp_dim']}; ViT: {t['vit_readout']} readout, "
                        f"{t['vit_position_embedding']} position embedding, goal concatenated"],
        ["ConvNet", f"channels {d['convnet']['channels']}, kernel {d['convnet']['kernel']}, "
                    f"stride {d['convnet']['stride']}, global average pool, goal concatenated"],
        ["encoder parameters", ", ".join(f"{k} {v['encoder']:,}" for k, v in d["params"].items())
         + f" (largest ratio {d['capacity']['max_ratio']:.2f}, limit "
           f"{d['capacity']['limit']:.0f}x: {'met' if d['capacity']['within_limit'] else 'NOT met'})"],
        ["actor parameters", ", ".join(f"{k} {v['actor']:,}" for k, v in d["params"].items())],
        ["SAC", f"batch {sac['batch_size']}, {sac['num_envs']} envs x {sac['updates_per_step']} "
                f"updates per vector step = {sac['sampled_per_env_step']:g} sampled transitions "
                f"per env step (paper: 32), buffer {sac['buffer_size']:,}, gamma {sac['gamma']}, "
                f"alpha from {sac['init_alpha']} at lr {sac['alpha_lr']}"],
        ["seeds and updates per agent",
         "; ".join(f"{LABELS[k]} {v['seeds']} x {v['updates_per_agent']:,} updates "
                   f"({v['env_steps_per_agent']:,} env steps)" for k, v in d["methods"].items())],
        ["critic layouts", "; ".join(LAYOUT_LABELS[k] for k in d["layouts"])],
        ["goals", f"{g['min_m']:g}-{g['max_m']:g} m, lambda = {g['lambda_m']:g} m: d-hat "
                  f"{g['d_hat_at_start'][0]:.2f}-{g['d_hat_at_start'][1]:.2f} at the start, "
                  f"{g['d_hat_at_arrival']:.2f} on arrival; {g['max_steps']} steps per episode"],
    ]
    out = [("h", "What this scale trains"), ("table", ["", "this scale"], rows)]
    if d.get("relaxed"):
        out.append(("p", "Relaxed from the paper at this scale: " + "; ".join(d["relaxed"]) + "."))
    return out


def layout_blocks(methods: dict) -> list:
    """Per critic layout, every method's learning summary, updates per agent and final alpha
    (the methods stage's by_layout), with the per-layout figures."""
    by = methods.get("by_layout")
    if not by:
        return []
    out = [("h", "Critic layouts"),
           ("p", "Every SAC method trained under each critic layout: " + "; ".join(
               f"{k}: {LAYOUT_LABELS[k]}" for k in by) + ". alpha settled = over the last quarter "
               "of the run the seed-median log alpha drifted at under a quarter of Adam's full "
               "rate (alpha_lr per update): a still-falling alpha is not settled.")]
    rows = []
    for layout, records in by.items():
        for name, r in records.items():
            s = r["summary"]
            alpha = [a for a in r["final_alpha"] if a is not None and math.isfinite(a)]
            rows.append([layout, LABELS[name], r["seeds"], f"{r['updates_per_agent']:,}",
                         fmt(s["auc_success"]), fmt(s["final_success"]),
                         fmt(min(alpha)) + "–" + fmt(max(alpha)) if alpha else "–",
                         "yes" if r["alpha_settled"] else "no"])
    out.append(("table", ["layout", "method", "seeds", "updates per agent", "AUC success",
                          "final success", "final alpha (seeds)", "alpha settled"], rows))
    layouts = list(by)
    for layout in layouts[1:]:
        out.append(("img", f"methods/learning_curves_{layout}.png", f"curves, {layout} critic"))
    out.append(("img", "methods/alpha_and_updates.png", "success and alpha against updates"))
    return out
