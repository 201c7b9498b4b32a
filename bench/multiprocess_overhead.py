"""Multi-process overhead: steps/s of one process with 2 CPU devices vs 2 processes with one
CPU device each (gloo collectives over 127.0.0.1), the same seeds and config.

Both are `gtrl train` runs of one config (seeds sharded over the 2 devices by the same
("seed", "env") mesh); steps/s is metrics.csv's (env steps of all agents per second of the
compiled chunks), the median over the chunks after the first (which includes the compile).
The per-seed metrics of the two runs are compared too: they must agree.

    python bench/multiprocess_overhead.py --preset smoke --chunks 5 \
        --out bench/multiprocess_overhead_cpu.json
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import shlex
import socket
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
TIMING = {"steps_per_s", "updates_per_s", "wall_s"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _train_args(args, out) -> list[str]:
    return [sys.executable, "-m", "cli", "train", "--out", str(out), "--preset", args.preset,
            "--seeds", str(args.seeds), "--total-steps", str(args.chunks * args.chunk_steps),
            "--chunk-steps", str(args.chunk_steps), "--checkpoint-every", "0", "--no-progress"]


def run_one_process(args, out) -> float:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
           "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    t0 = time.perf_counter()
    subprocess.run(_train_args(args, out), env=env, cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run_processes(args, out, n: int = 2) -> float:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    port = _free_port()
    t0 = time.perf_counter()
    procs = [subprocess.Popen(_train_args(args, out) + [
        "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n), "--process-id", str(i)],
        env=env, cwd=ROOT, stdout=subprocess.DEVNULL) for i in range(n)]
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a training process failed: exit codes {codes}")
    return time.perf_counter() - t0


def measure(out) -> dict:
    rows = _rows(out / "metrics.csv")
    steady = [float(r["steps_per_s"]) for r in rows[1:]] or [float(rows[0]["steps_per_s"])]
    return {"steps_per_s": statistics.median(steady), "steps_per_s_chunks": steady,
            "first_chunk_s": float(rows[0]["wall_s"])}


def max_metric_difference(a, b) -> float:
    worst = 0.0
    for x, y in zip(_rows(a / "metrics_per_seed.csv"), _rows(b / "metrics_per_seed.csv")):
        for k in x:
            if k in TIMING or x[k] in ("", "nan"):
                continue
            fx, fy = float(x[k]), float(y[k])
            worst = max(worst, abs(fx - fy) / max(1.0, abs(fx)))
    return worst


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="smoke")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--chunks", type=int, default=5)
    p.add_argument("--chunk-steps", type=int, default=100)
    p.add_argument("--machine", default=platform.processor() or platform.machine(),
                   help="the machine, by its hardware (e.g. '2-core AMD EPYC (Zen 4)')")
    p.add_argument("--out", default=None, help="JSON file for the results")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="gtrl-mp-bench-") as tmp:
        tmp = pathlib.Path(tmp)
        wall1 = run_one_process(args, tmp / "one")
        wall2 = run_processes(args, tmp / "two")
        one, two = measure(tmp / "one"), measure(tmp / "two")
        diff = max_metric_difference(tmp / "one", tmp / "two")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    result = {"machine": args.machine, "date": time.strftime("%Y-%m-%d"), "commit": commit,
              "command": shlex.join(["python", "bench/multiprocess_overhead.py",
                                     *(argv or sys.argv[1:])]),
              "config": {"preset": args.preset, "seeds": args.seeds, "chunks": args.chunks,
                         "chunk_steps": args.chunk_steps},
              "one_process_two_devices": {**one, "wall_s": wall1},
              "two_processes_one_device_each": {**two, "wall_s": wall2},
              "overhead": one["steps_per_s"] / two["steps_per_s"] - 1.0,
              "max_relative_metric_difference": diff}
    print(f"{'layout':34s} {'steps/s':>9s} {'first chunk s':>14s} {'wall s':>8s}")
    for name, r in (("1 process, 2 CPU devices", result["one_process_two_devices"]),
                    ("2 processes, 1 CPU device each", result["two_processes_one_device_each"])):
        print(f"{name:34s} {r['steps_per_s']:9.1f} {r['first_chunk_s']:14.1f} {r['wall_s']:8.1f}")
    print(f"2 processes: {two['steps_per_s'] / one['steps_per_s']:.2f}x the steps/s of 1 process "
          f"({100 * result['overhead']:+.0f}% time per step); largest relative difference of the "
          f"per-seed metrics: {diff:.2g}")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
