"""Latency of one decision of the numpy robot runtime on one CPU core (optionally vs onnxruntime).

    python bench/inference_latency.py [--model got] [--repeats 2000] [--rounds 5] [--json out.json]
    python bench/inference_latency.py --peer onnxruntime [--peer-variant plain,goal_row] [--ort-profile]

Builds the default actor (random init: latency does not depend on the values), exports it,
loads it with `gtrl_jax.runtime.inference` and times `policy.act` on fresh random observations
(16 of them in turn, so caches are as cold as on a robot). BLAS thread counts are pinned to
--blas-threads (default 1) before numpy is imported (OMP/OpenBLAS/MKL; also through
threadpoolctl when it is installed); --openblas-core sets OPENBLAS_CORETYPE the same way, and
the JSON and the header name the kernel family OpenBLAS runs. The calls run in --rounds rounds a second apart:
on a shared machine the neighbours' load moves whole rounds, so the table gives the median and
p99 over all calls and the spread of the round medians. `--inputs stacker` feeds the policy
as the robot does: each call's stack comes from `FrameStacker.push` of a new raw frame just
before the (timed) call, so it is in cache, as on the robot.

`--peer onnxruntime` also exports the same policy to ONNX (bench/onnx_policy.py: the Flax
graph written literally, variants `plain` and `goal_row`) and times onnxruntime (CPU, one
intra-op and one inter-op thread, ORT_ENABLE_ALL, sequential) against the numpy runtime's
`act_normalized` (the same output, tanh(mean)), interleaved: every call index i runs each
runtime in turn on the same input (order rotated each time; --interleave-block B runs blocks
of B calls per runtime instead), so machine noise hits all of them alike. The table adds the
ratio numpy/ORT of the medians, of the p99s and the median of the per-call (paired) ratios.
`--ort-profile` also writes ORT's profile of the goal_row variant and its optimised graphs
(next to --json) and prints the op types after ORT's fusions and the top ops by time.
onnx/onnxruntime are imported only with --peer: the runtime itself stays numpy-only.
"""
import argparse
import os
import sys


def _pre_numpy(argv) -> tuple[int, str | None]:
    """--blas-threads and --openblas-core, read before numpy is imported (OpenBLAS reads
    its environment when it loads; a bad thread count: 1 here, the error later)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--blas-threads", default="1")
    pre.add_argument("--openblas-core", default=None)
    known = pre.parse_known_args(argv)[0]
    value = known.blas_threads
    return (int(value) if value.isdigit() and int(value) > 0 else 1), known.openblas_core


BLAS_THREADS, OPENBLAS_CORE = _pre_numpy(sys.argv[1:])
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = str(BLAS_THREADS)
if OPENBLAS_CORE:
    os.environ["OPENBLAS_CORETYPE"] = OPENBLAS_CORE

import collections  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

PEER_VARIANTS = ("plain", "goal_row")


def _limit_blas(threads: int) -> dict:
    """Apply the BLAS thread count through threadpoolctl if installed (env vars are set anyway)."""
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
    except ImportError:
        return {"via": "env (OMP/OPENBLAS/MKL_NUM_THREADS before numpy import)"}
    limiter = threadpool_limits(threads, user_api="blas")
    return {"via": "threadpoolctl", "_keep": limiter,
            "pools": [{k: p.get(k) for k in ("internal_api", "num_threads", "version")}
                      for p in threadpool_info() if p.get("user_api") == "blas"]}


def _openblas_core() -> str:
    """The kernel family the loaded OpenBLAS uses ("" if numpy's BLAS is not OpenBLAS): with
    DYNAMIC_ARCH it picks one per CPU at load, and falls back to an older family on CPUs
    newer than itself (OpenBLAS 0.3.31 runs AMD Zen 5 on its AVX2 Haswell kernels)."""
    import ctypes
    with open("/proc/self/maps") as f:
        libs = sorted({line.split()[-1] for line in f if "openblas" in line.lower()
                       and line.split()[-1].startswith("/")})
    for path in libs:
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                     "openblas_get_corename64_", "openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return ""


def _stats(ms) -> dict:
    rounds = np.median(ms, axis=1)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "round_median_ms": [float(v) for v in rounds]}


def _ort_session(ort, model, **extra):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    for key, value in extra.items():
        setattr(so, key, value)
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def _op_types(graph) -> dict:
    c = collections.Counter((f"{n.domain}:" if n.domain else "") + n.op_type for n in graph.node)
    return dict(sorted(c.items(), key=lambda kv: (-kv[1], kv[0])))


def _optimised_graph(ort, onnx, model, path) -> dict:
    """ORT's graph after ORT_ENABLE_ALL: op types, new (fused) ops, fusion passes seen in names."""
    _ort_session(ort, model, optimized_model_filepath=path, log_severity_level=3)
    opt = onnx.load(path)
    before, after = _op_types(model.graph), _op_types(opt.graph)
    passes = collections.Counter(part for n in opt.graph.node for part in n.name.split("/")
                                 if part.endswith("Fusion"))
    passes.update("GeluFusion" for n in opt.graph.node if n.op_type == "Gelu" and n.domain)
    passes.update("GemmActivationFusion" for n in opt.graph.node if n.op_type == "FusedGemm")
    return {"path": path, "nodes_before": len(model.graph.node), "nodes_after": len(opt.graph.node),
            "op_types_before": before, "op_types_after": after,
            "new_op_types": [k for k in after if k not in before], "fusion_passes": dict(passes)}


def _ort_profile(ort, model, inputs, calls, prefix) -> dict:
    """Profile `calls` runs; per-run kernel time by op type and by node (µs)."""
    sess = _ort_session(ort, model, enable_profiling=True, profile_file_prefix=prefix)
    for i in range(calls):
        image, goal = inputs[i % len(inputs)]
        sess.run(None, {"image": image, "goal": goal})
    path = sess.end_profiling()
    with open(path) as f:
        events = json.load(f)
    by_op, by_node = collections.Counter(), collections.Counter()
    runs = [e["dur"] for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"]
            by_node[e["name"][:-len("_kernel_time")] + " [" + e["args"]["op_name"] + "]"] += e["dur"]
    n = max(len(runs), 1)
    total = sum(by_op.values())
    row = lambda kv: {"name": kv[0], "us_per_run": kv[1] / n, "share": kv[1] / total}  # noqa: E731
    return {"path": path, "runs": len(runs), "model_run_median_us": float(np.median(runs)) if runs else None,
            "kernel_us_per_run": total / n, "top_ops": [row(kv) for kv in by_op.most_common()],
            "top_nodes": [row(kv) for kv in by_node.most_common(12)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="got", choices=["got", "vit", "convnet"])
    ap.add_argument("--repeats", type=int, default=2000, help="timed calls per round (per runtime)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds, a second apart")
    ap.add_argument("--inputs", default="cold", choices=["cold", "stacker"],
                    help="cold: 16 random stacks in turn; stacker: FrameStacker.push before each call")
    ap.add_argument("--json", default="bench/inference_latency.json")
    ap.add_argument("--blas-threads", type=int, default=1,
                    help="numpy BLAS threads (set before numpy is imported)")
    ap.add_argument("--openblas-core", default=None, metavar="NAME",
                    help="OpenBLAS kernel family (sets OPENBLAS_CORETYPE before numpy is "
                         "imported), e.g. SkylakeX for AVX-512 on CPUs OpenBLAS does not know yet")
    ap.add_argument("--peer", choices=["onnxruntime"], help="also time this runtime, interleaved")
    ap.add_argument("--peer-variant", default=None,
                    help="comma list of ONNX variants (plain, goal_row); default both "
                         "(plain only for convnet)")
    ap.add_argument("--peer-gelu", default="erf", choices=["erf", "op"],
                    help="ONNX GELU: erf (Erf-op pattern, ORT fuses it into its Gelu kernel) or "
                         "op (opset-20 Gelu)")
    ap.add_argument("--interleave-block", type=int, default=1,
                    help="with --peer: calls per runtime before switching (1 = round-robin per call)")
    ap.add_argument("--ort-profile", action="store_true",
                    help="with --peer: profile ORT's goal_row variant, list its fused ops")
    args = ap.parse_args()
    if args.repeats < 1 or args.rounds < 1:
        ap.error("--repeats and --rounds must be at least 1")
    if args.blas_threads < 1 or args.interleave_block < 1:
        ap.error("--blas-threads and --interleave-block must be at least 1")
    if (args.ort_profile or args.peer_variant) and not args.peer:
        ap.error("--peer-variant and --ort-profile need --peer onnxruntime")
    variants = []
    if args.peer:
        default = "plain" if args.model == "convnet" else ",".join(PEER_VARIANTS)
        variants = [v.strip() for v in (args.peer_variant or default).split(",") if v.strip()]
        bad = [v for v in variants if v not in PEER_VARIANTS]
        if bad or not variants or len(set(variants)) != len(variants):
            ap.error(f"--peer-variant must be a comma list of {PEER_VARIANTS}, got {args.peer_variant!r}")
        if args.model == "convnet" and "goal_row" in variants:
            ap.error("goal_row needs a token-0 readout; the convnet has plain only")
        if args.ort_profile and "goal_row" not in variants:
            ap.error("--ort-profile profiles the goal_row variant: include it in --peer-variant")
    blas = _limit_blas(args.blas_threads)

    import jax

    from envs.env_config import EnvConfig
    from gtrl_jax.runtime import inference
    from gtrl_jax.runtime.robot import FrameStacker
    from gtrl_jax.export import export_policy
    from gtrl_jax.model_config import ModelConfig
    from gtrl_jax.networks import make_networks

    cfg, env_config = ModelConfig(encoder=args.model), EnvConfig()  # the default: RGB 160x120 x4
    shape = env_config.image_shape
    params = make_networks(cfg, shape).init(jax.random.PRNGKey(0))
    models = {}
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "policy.npz")
        export_policy(params, cfg, path, env_config)
        policy = inference.load(path)
        if args.peer:
            import onnx
            import onnxruntime as ort
            from onnx_policy import build_onnx

            models = {v: build_onnx(path, v, args.peer_gelu) for v in variants}
    rng = np.random.default_rng(0)
    inputs = [(rng.integers(0, 256, shape, np.uint8),  # goal (d̂, Δφ̂) in [0, 1] x [-1, 1]
               rng.uniform((0.0, -1.0), (1.0, 1.0)).astype(np.float32)) for _ in range(16)]
    stacker = FrameStacker(env_config.image_height, env_config.image_width, env_config.channels,
                           env_config.frames)
    frames = [rng.integers(0, 256, (env_config.image_height, env_config.image_width, 3), np.uint8)
              for _ in range(16)]

    # runtimes: (name, call(image, goal) -> action); numpy alone keeps timing `act` as before
    runners = [("numpy", policy.act_normalized if args.peer else policy.act)]
    sessions = {}
    for v, model in models.items():
        sess = sessions[v] = _ort_session(ort, model)
        runners.append((f"ort_{v}", lambda image, goal, s=sess: s.run(
            ["action"], {"image": image, "goal": goal})[0]))
    diffs = {}
    for name, call in runners:  # warm-up, and the peers' agreement with the numpy runtime
        for _ in range(2 if args.peer else 1):
            for image, goal in inputs:
                out = call(image, goal)
                if name != "numpy":
                    ref = policy.act_normalized(image, goal)
                    diffs[name] = max(diffs.get(name, 0.0), float(np.max(np.abs(out - ref))))

    block = args.interleave_block if args.peer else 1
    times = np.empty((len(runners), args.rounds, args.repeats))
    for r in range(args.rounds):
        if r:
            time.sleep(1.0)
        for start in range(0, args.repeats, block):
            calls = range(start, min(start + block, args.repeats))
            batch = [(stacker.push(frames[i % len(frames)]) if args.inputs == "stacker"
                      else inputs[i % len(inputs)][0], inputs[i % len(inputs)][1]) for i in calls]
            k = start // block
            for j in [(k + jj) % len(runners) for jj in range(len(runners))]:  # rotated order
                call = runners[j][1]
                for i, (image, goal) in zip(calls, batch):
                    t0 = time.perf_counter()
                    call(image, goal)
                    times[j, r, i] = time.perf_counter() - t0
    ms = times * 1e3
    base = _stats(ms[0])
    result = {
        "model": args.model, "image": f"{shape[1]}x{shape[0]}x{shape[2]}",
        "inputs": args.inputs, "repeats": args.repeats, "rounds": args.rounds,
        **base,
        "threads": args.blas_threads, "blas_threads": {k: v for k, v in blas.items() if k != "_keep"},
        "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(), "numpy": np.__version__,
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", ""),
        "openblas_core": _openblas_core(),
    }
    rows = [("numpy", base, None)]
    if args.peer:
        result.update(numpy_call="act_normalized", interleave_block=block,
                      interleave="round-robin per call, order rotated" if block == 1 else
                      f"blocks of {block} calls per runtime, order rotated",
                      ort={"version": ort.__version__, "onnx": onnx.__version__,
                           "gelu": args.peer_gelu, "intra_op_num_threads": 1,
                           "inter_op_num_threads": 1, "graph_optimization_level": "ORT_ENABLE_ALL",
                           "execution_mode": "ORT_SEQUENTIAL", "provider": "CPUExecutionProvider"},
                      peers={})
        for j, (name, _) in enumerate(runners[1:], start=1):
            s = _stats(ms[j])
            s.update(ratio_numpy_over_ort_median=base["median_ms"] / s["median_ms"],
                     ratio_numpy_over_ort_p99=base["p99_ms"] / s["p99_ms"],
                     paired_ratio_median=float(np.median(ms[0] / ms[j])),
                     max_abs_diff_vs_numpy=diffs[name])
            result["peers"][name] = s
            rows.append((name, s, s))
    print(f"numpy {np.__version__}, OpenBLAS core {result['openblas_core'] or '(not OpenBLAS)'}"
          + (f" (OPENBLAS_CORETYPE={OPENBLAS_CORE})" if OPENBLAS_CORE else ""))
    print(f"{'runtime':13} {'model':8} {'image':12} {'median ms':>10} {'p99 ms':>8} {'mean ms':>8} "
          f"{'round medians ms (min-max)':>27}" + (f" {'numpy/this: median':>19} {'p99':>6} "
                                                   f"{'paired':>6}" if args.peer else ""))
    for name, s, peer in rows:
        rm = s["round_median_ms"]
        line = (f"{name:13} {args.model:8} {result['image']:12} {s['median_ms']:10.3f} "
                f"{s['p99_ms']:8.3f} {s['mean_ms']:8.3f} {min(rm):>19.3f} - {max(rm):.3f}")
        if peer:
            line += (f" {peer['ratio_numpy_over_ort_median']:19.2f} "
                     f"{peer['ratio_numpy_over_ort_p99']:6.2f} {peer['paired_ratio_median']:6.2f}")
        print(line)
    if args.peer:
        print("max |ORT - numpy| on the warm-up inputs: "
              + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))
    if args.ort_profile:
        stem = os.path.splitext(args.json)[0]
        result["ort_graphs"] = {v: _optimised_graph(ort, onnx, m, f"{stem}_ort_{v}_optimized.onnx")
                                for v, m in models.items()}
        prof = _ort_profile(ort, models["goal_row"], inputs, min(args.repeats, 500),
                            f"{stem}_ort_goal_row_profile")
        result["ort_profile_goal_row"] = prof
        for v, g in result["ort_graphs"].items():
            print(f"ORT {v}: {g['nodes_before']} -> {g['nodes_after']} nodes; after fusion: "
                  + ", ".join(f"{k}×{c}" for k, c in g["op_types_after"].items()))
            print(f"    new op types: {', '.join(g['new_op_types'])}; fusion passes: "
                  + ", ".join(f"{k}×{c}" for k, c in g["fusion_passes"].items()))
        print(f"ORT goal_row profile ({prof['runs']} runs, {prof['path']}): model_run median "
              f"{prof['model_run_median_us']:.0f} us, kernels {prof['kernel_us_per_run']:.0f} us/run")
        for row in prof["top_ops"][:10]:
            print(f"    {row['name']:28} {row['us_per_run']:8.1f} us/run {100 * row['share']:5.1f} %")
        print("  top nodes:")
        for row in prof["top_nodes"][:10]:
            print(f"    {row['name'][:70]:70} {row['us_per_run']:8.1f} us/run {100 * row['share']:5.1f} %")
    with open(args.json, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
