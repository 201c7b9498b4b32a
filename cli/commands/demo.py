"""`gtrl demo`: the whole product on a laptop CPU in a few minutes (what `make demo` runs).

1. camera snapshots of the lab and the office (what the robot sees);
2. an env-throughput table on this machine;
3. SAC training of the CPU-sized `demo` preset (open room, near goals) with its metrics.csv,
   TensorBoard events, learning-curve PNG and checkpoints;
4. the paper's evaluation protocol on the trained agent;
5. export to numpy weights and a check of the numpy robot runtime against the JAX actor.
Everything lands in one folder under runs/ (a new numbered folder if OUT already exists).
"""
from __future__ import annotations

import json
import pathlib
import time

from gtrl_common.errors import GTRLError

NAME = "demo"
HELP = "Run the whole pipeline at CPU size: camera snapshots, env speed, training, eval, export"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (numbered if it exists)")
    parser.add_argument("--total-steps", type=int, default=None,
                        help="override the demo preset's env steps (shorter = faster, learns less)")


def _fresh_folder(out: pathlib.Path) -> pathlib.Path:
    if not out.exists() or not any(out.iterdir()):
        return out
    for i in range(2, 10_000):
        candidate = out.with_name(f"{out.name}-{i}")
        if not candidate.exists():
            return candidate
    raise GTRLError(f"too many {out}-N folders; remove some")


def run(args) -> int:
    from cli import main as cli

    out = _fresh_folder(pathlib.Path(args.out))
    out.mkdir(parents=True, exist_ok=True)
    train_flags = [] if args.total_steps is None else ["--total-steps", str(args.total_steps)]
    stages = [
        ("camera snapshots: lab", ["render", "--world", "lab", "--out", str(out / "camera_lab.png")]),
        ("camera snapshots: office", ["render", "--world", "office", "--out",
                                      str(out / "camera_office.png")]),
        ("env throughput (this CPU)", ["bench-env", "--world", "lab", "--n-envs", "1", "16",
                                       "--sizes", "80x60", "--json", str(out / "env_throughput.json")]),
        ("training (demo preset)", ["train", "--preset", "demo", "--out", str(out / "train"),
                                    *train_flags]),
        ("evaluation (fixed start/goal set)", ["eval", "--run", str(out / "train"),
                                               "--json", str(out / "eval.json")]),
        ("export to numpy", ["export", "--run", str(out / "train"), "--out",
                             str(out / "policy.npz")]),
    ]
    t0 = time.time()
    for title, argv in stages:
        print(f"\n== gtrl demo: {title} ==  (gtrl {' '.join(argv)})", flush=True)
        code = cli.main(argv)
        if code:
            print(f"gtrl demo: stage '{title}' failed (exit {code}); outputs so far are in {out}")
            return code
    print("\n== gtrl demo: numpy robot runtime vs JAX actor ==", flush=True)
    from eval.parity import runtime_parity

    summary = runtime_parity(out / "train", out / "policy.npz")
    evaluation = json.loads((out / "eval.json").read_text())
    summary["eval_success"] = evaluation["agents"][0]["summary"]["success"]["mean"]
    summary["outputs"] = sorted(p.name for p in out.iterdir())
    summary["wall_s"] = round(time.time() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"numpy runtime: max |a_numpy - a_jax| = {summary['parity_max_abs']:.2e} over "
          f"{summary['parity_observations']} env observations; median decision "
          f"{summary['numpy_median_ms']:.2f} ms")
    print(f"eval success rate {summary['eval_success']:.0%}; everything is in {out}/ "
          f"({summary['wall_s']:.0f} s)")
    return 0
