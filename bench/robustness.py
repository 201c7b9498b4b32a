"""Domain randomisation and pedestrians: GTRL policies trained in the lab three ways, tested
four ways.

Each variant is trained exactly as `gtrl study`'s GTRL method (expert demonstrations in the lab
-> imitation pre-training -> SAC from the pre-trained GoT, the scale's seeds and env steps):
  plain   the lab as it is
  dr      with envs/randomization.py's training ranges (demonstrations too)
  crowd   with 8 pedestrians walking the lab (envs/pedestrians.py; the expert's look-ahead)
  dr_layout  dr, and each piece of furniture absent from an episode with probability 0.15
Every agent is then evaluated, unchanged, on the fixed evaluation sets of
  lab            the plain lab
  lab_held_out   a randomised lab with the wider held-out ranges that no training saw
  lab_crowd      the lab with 8 pedestrians
  office         the unseen office (plain)
and the privileged expert on the same sets. Each variant is a study folder (resumable: run the
same command again after a stop); writes OUT/results.json and prints the table.

    python bench/robustness.py --out runs/robustness-demo                  # demo scale, a CPU
    python bench/robustness.py --out /tmp/rb --variants plain dr --tests lab office
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time


def variants() -> dict:
    from envs.randomization import overrides_of, training_ranges
    dr = overrides_of(training_ranges(), changed_only=True)
    return {"plain": {}, "dr": dr, "crowd": {"pedestrians": 8},
            "dr_layout": {**dr, "randomization.remove_p": 0.15}}


def tests() -> dict:
    from envs.randomization import ranges
    off = ranges("off")
    return {"lab": ("lab", {**off, "pedestrians": 0}),
            "lab_held_out": ("lab", {**ranges("held-out"), "pedestrians": 0}),
            "lab_crowd": ("lab", {**off, "pedestrians": 8}),
            "office": ("office", {**off, "pedestrians": 0})}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder of the study folders and results.json")
    p.add_argument("--scale", default="demo", help="study scale the policies are trained at")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="study scale overrides (as `gtrl study --set`)")
    p.add_argument("--variants", nargs="+", default=list(variants()), choices=list(variants()))
    p.add_argument("--tests", nargs="+", default=list(tests()), choices=list(tests()))
    p.add_argument("--eval-seeds", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from envs import make_env
    from envs.expert import Expert
    from eval.evaluate import evaluate_expert, evaluate_run
    from eval.protocol import write_json
    from eval.study.core import Study
    from eval.study.scales import scale
    from eval.throughput import parse_override
    from gtrl_common import dataclass_flags

    out = pathlib.Path(args.out)
    overrides = dict(parse_override(item) for item in args.set)
    try:                                # a re-run adds to what an earlier one measured
        results = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        results = {}
    results.update({"scale": args.scale, "overrides": overrides, "eval_seeds": args.eval_seeds,
                    "eval_episodes": args.eval_episodes, "variants_env": variants(),
                    "tests_env": tests()})
    table = results.setdefault("table", {})

    def summary(res):
        mean = lambda k: sum(r["summary"][k]["mean"] for r in res) / len(res)
        return {"success_mean": mean("success"), "collision_mean": mean("collision"),
                "per_agent": [r["summary"]["success"]["mean"] for r in res]}

    base = None
    for name in args.variants:
        extra = {f"env.{k}": v for k, v in variants()[name].items()}
        study = Study(out / name, scale(args.scale, {**overrides, **extra}), "lab",
                      progress=not args.no_progress)
        study.open()
        base = base or study
        t0 = time.perf_counter()
        run = study.method_run("gtrl")
        row = table.setdefault(name, {})
        row["train_s"] = row.get("train_s") or round(time.perf_counter() - t0, 1)
        for test in args.tests:
            world, env_changes = tests()[test]
            t0 = time.perf_counter()
            res = evaluate_run(run, None, world, args.eval_seeds, args.eval_episodes, "all",
                               out / name / f"eval_{test}.json", env_changes)["results"]
            row[test] = {**summary(res), "wall_s": round(time.perf_counter() - t0, 1)}
            print(f"{name:6s} {test:13s} success {row[test]['success_mean']:.3f} collision "
                  f"{row[test]['collision_mean']:.3f} (agents "
                  f"{', '.join(f'{x:.2f}' for x in row[test]['per_agent'])})", flush=True)
            write_json(out / "results.json", results)
    # the privileged expert on the same sets (the env as the base study's, changed per test)
    row = table.setdefault("expert", {})
    for test in args.tests:
        world, env_changes = tests()[test]
        env = make_env(world, dataclass_flags.replace(base.base_config().env, **env_changes))
        row[test] = summary([evaluate_expert(env, Expert(env), world, args.eval_seeds,
                                             args.eval_episodes)])
        print(f"expert {test:13s} success {row[test]['success_mean']:.3f}", flush=True)
    write_json(out / "results.json", results)
    names = list(tests())
    print("\n| trained | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for name, row in table.items():
        print(f"| {name} | " + " | ".join(f"{row[t]['success_mean']:.3f}" if t in row else "–"
                                         for t in names) + " |")
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
