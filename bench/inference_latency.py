"""Latency of one decision of the numpy robot runtime on one CPU core.

    python bench/inference_latency.py [--model got] [--repeats 2000] [--rounds 5] [--json out.json]

Builds the default actor (random init: latency does not depend on the values), exports it,
loads it with `gtrl_jax.inference` and times `policy.act` on fresh random observations
(16 of them in turn, so caches are as cold as on a robot). Thread counts are pinned to 1
before numpy is imported (OMP/OpenBLAS/MKL). The calls run in --rounds rounds a second apart:
on a shared machine the neighbours' load moves whole rounds, so the table gives the median and
p99 over all calls and the spread of the round medians. `--inputs stacker` feeds the policy
as the robot does: each call's stack comes from `FrameStacker.push` of a new raw frame just
before the (timed) call, so it is in cache, as on the robot.
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="got", choices=["got", "vit", "convnet"])
    ap.add_argument("--repeats", type=int, default=2000, help="timed calls per round")
    ap.add_argument("--rounds", type=int, default=5, help="rounds, a second apart")
    ap.add_argument("--inputs", default="cold", choices=["cold", "stacker"],
                    help="cold: 16 random stacks in turn; stacker: FrameStacker.push before each call")
    ap.add_argument("--json", default="bench/inference_latency.json")
    args = ap.parse_args()
    if args.repeats < 1 or args.rounds < 1:
        ap.error("--repeats and --rounds must be at least 1")

    import jax

    from gtrl_jax import inference
    from gtrl_jax.robot import FrameStacker
    from gtrl_jax.export import export_policy
    from gtrl_jax.model_config import ModelConfig
    from gtrl_jax.networks import make_networks

    cfg = ModelConfig(encoder=args.model)
    params = make_networks(cfg).init(jax.random.PRNGKey(0))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "policy.npz")
        export_policy(params, cfg, path, v_max=1.0, omega_max=np.pi / 2, goal_lambda=15.0)
        policy = inference.load(path)
    rng = np.random.default_rng(0)
    shape = (cfg.image_height, cfg.image_width, cfg.in_channels)
    inputs = [(rng.integers(0, 256, shape, np.uint8),
               rng.uniform(-1, 1, 2).astype(np.float32)) for _ in range(16)]
    stacker = FrameStacker(cfg.image_height, cfg.image_width, cfg.channels, cfg.frames)
    frames = [rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), np.uint8)
              for _ in range(16)]
    for image, goal in inputs:  # warm-up
        policy.act(image, goal)
    times = np.empty((args.rounds, args.repeats))
    for r in range(args.rounds):
        if r:
            time.sleep(1.0)
        for i in range(args.repeats):
            image, goal = inputs[i % len(inputs)]
            if args.inputs == "stacker":
                image = stacker.push(frames[i % len(frames)])
            t0 = time.perf_counter()
            policy.act(image, goal)
            times[r, i] = time.perf_counter() - t0
    ms = times * 1e3
    rounds = np.median(ms, axis=1)
    result = {
        "model": args.model, "image": f"{cfg.image_width}x{cfg.image_height}x{cfg.in_channels}",
        "inputs": args.inputs, "repeats": args.repeats, "rounds": args.rounds,
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()),
        "round_median_ms": [float(v) for v in rounds],
        "threads": 1, "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(), "numpy": np.__version__,
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", ""),
    }
    print(f"{'model':8} {'image':12} {'median ms':>10} {'p99 ms':>8} {'mean ms':>8} "
          f"{'round medians ms (min-max)':>27}")
    print(f"{args.model:8} {result['image']:12} {result['median_ms']:10.3f} "
          f"{result['p99_ms']:8.3f} {result['mean_ms']:8.3f} "
          f"{rounds.min():>19.3f} - {rounds.max():.3f}")
    with open(args.json, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
