"""`gtrl train`: train GoT-SAC agents (vmapped seeds) into a run folder, resumable.

    gtrl train --preset paper --out runs/paper --seeds 5
    gtrl train --preset smoke --out /tmp/smoke --env.image-width 32 --model.blocks 2
    gtrl train --out runs/paper --resume [--total-steps 200000]
    gtrl train --preset paper --out runs/ft --init pretrained.npz   # DIL encoder + actor

RUN/ holds config.json (the resolved TrainConfig), metrics.csv, metrics_per_seed.csv, tb/,
learning_curve.png and checkpoints/ (see train/logging.py and train/checkpoint.py).
"""
from __future__ import annotations

import json
import os
import pathlib
import sys
import time

from gtrl_jax import configs
from gtrl_jax.errors import GTRLError
from gtrl_jax.model_config import ModelConfig

NAME = "train"
HELP = "Train GoT-SAC agents (one compiled, vmapped run over seeds) into a run folder"


def add_arguments(parser) -> None:
    from envs.env_config import EnvConfig
    from train.config import PRESETS, TrainConfig

    parser.add_argument("--preset", default=None,
                        help=f"starting configuration: one of {sorted(PRESETS)} (default paper; "
                             f"with --resume the run's own config)")
    parser.add_argument("--out", required=True, help="run folder to create (or to resume)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its newest checkpoint")
    parser.add_argument("--init", default=None, metavar="PATH",
                        help="pre-trained encoder + actor: a policy export .npz (gtrl export / "
                             "imitation pre-training) whose model config matches this run's")
    parser.add_argument("--stop-after", type=int, default=None, metavar="CHUNKS",
                        help="stop after this many chunks (the run stays resumable)")
    parser.add_argument("--distributed", action="store_true",
                        help="multi-host: call jax.distributed.initialize() first (run the same "
                             "command on every host; coordinator from the cluster environment)")
    configs.add_arguments(parser, TrainConfig, skip=("env", "model"))
    configs.add_arguments(parser, EnvConfig, prefix="env.")
    configs.add_arguments(parser, ModelConfig, prefix="model.")


def resolve(args):
    """(TrainConfig, resume?) from the flags; validates paths and overrides."""
    from envs.env_config import EnvConfig
    from train import checkpoint
    from train import config as tc

    out = pathlib.Path(args.out)
    train_kw = configs.overrides(args, tc.TrainConfig)
    train_kw.pop("env", None)
    train_kw.pop("model", None)
    env_kw = configs.overrides(args, EnvConfig, prefix="env.")
    model_kw = configs.overrides(args, ModelConfig, prefix="model.")
    if args.resume:
        if args.init:
            raise GTRLError("--init only applies to a new run; --resume continues from the "
                            "run's checkpoint")
        saved_path = out / "config.json"
        if not saved_path.is_file():
            raise GTRLError(f"--resume: {out} has no config.json; is it a run folder written "
                            f"by `gtrl train --out`?")
        try:
            saved = json.loads(saved_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise GTRLError(f"--resume: cannot read {saved_path} ({e})") from None
        saved_preset = saved.pop("_preset", None)
        base = tc.from_dict(saved)
        if args.preset is not None and args.preset != (saved_preset or args.preset):
            raise GTRLError(f"--resume: {out} was started from preset {saved_preset!r}, "
                            f"not {args.preset!r}; drop --preset")
        cfg = tc.build(base, train_kw, env_kw, model_kw)
        diffs = checkpoint.config_mismatch(base.to_dict(), cfg.to_dict())
        if diffs:
            raise GTRLError(f"--resume can only change {list(checkpoint.RESUMABLE_CHANGES)}; "
                            f"got {'; '.join(diffs)}")
        return cfg, True
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise GTRLError(f"--out {out} already exists and is not empty; pass --resume to "
                        f"continue that run or choose a new folder")
    if args.init is not None and not os.path.isfile(args.init):
        raise GTRLError(f"--init file {args.init!r} does not exist")
    if args.stop_after is not None and args.stop_after < 1:
        raise GTRLError(f"--stop-after must be >= 1, got {args.stop_after}")
    cfg = tc.build(tc.preset(args.preset or "paper"), train_kw, env_kw, model_kw)
    if args.init is not None and cfg.random_steps > 0 and "random_steps" not in train_kw:
        # Uniform-random warm-up actions would throw the pre-trained policy's hot start away.
        print(f"gtrl train: --init: random_steps {cfg.random_steps} -> 0 (the pre-trained policy "
              f"acts from the first step; pass --random-steps to keep a warm-up)", file=sys.stderr)
        cfg = configs.replace(cfg, random_steps=0)
    return cfg, False


def run(args) -> int:
    cfg, resume = resolve(args)
    if args.distributed:
        import jax
        jax.distributed.initialize()
    summary = train(cfg, args.out, resume=resume, init_path=args.init,
                    stop_after=args.stop_after, preset=args.preset or "paper")
    if summary:
        print(f"gtrl train: {args.out}: {summary['env_steps']} env steps/agent, return "
              f"{summary['return']:.1f} ± {summary['return_std']:.1f}, success "
              f"{summary['success_rate']:.2f} (last chunk, mean ± std over {cfg.seeds} seed(s))")
    return 0


def _write_json_atomic(path: pathlib.Path, obj) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def train(cfg, out_dir, resume: bool = False, init_path=None, stop_after: int | None = None,
          preset: str = "", program=None) -> dict | None:
    """Run (or continue) training into `out_dir`; returns the last chunk's summary row."""
    import jax

    from train import checkpoint, loop
    from train import logging as runlog

    out = pathlib.Path(out_dir)
    lead = jax.process_index() == 0
    prog = program or loop.get_program(cfg, loop.make_mesh(cfg.seeds, cfg.num_envs))
    ckpts = checkpoint.Checkpoints(out, keep=cfg.keep_checkpoints)
    if resume:
        state, meta = ckpts.restore(prog.abstract_state())
        diffs = checkpoint.config_mismatch(meta["config"], cfg.to_dict())
        if diffs:
            raise GTRLError(f"checkpoint in {out} was written with another config "
                            f"({'; '.join(diffs[:3])}); start a new --out folder")
        start = meta["chunk"] + 1
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": meta.get("preset")})
    else:
        init_params = None
        if init_path is not None:
            template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
            init_params = checkpoint.load_pretrained(init_path, cfg.model, template)
        state = prog.init(init_params)
        start = 0
        if lead:
            out.mkdir(parents=True, exist_ok=True)
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": preset})
    if start >= cfg.num_chunks:
        print(f"gtrl train: {out} already finished {cfg.num_chunks} chunks "
              f"({cfg.num_chunks * cfg.chunk_steps} env steps); raise --total-steps to go on")
        return None
    logger = runlog.RunLogger(out, cfg.num_chunks * cfg.chunk_steps, cfg.seeds,
                              start_chunk=start, start_steps=start * cfg.chunk_steps,
                              progress=cfg.progress and lead, enabled=lead)
    updates_before = loop._to_numpy(state.agent.updates).reshape(-1)[0] if resume else 0
    summary = None
    try:
        for chunk in range(start, cfg.num_chunks):
            t0 = time.perf_counter()
            state, metrics = prog.run_chunk(state)
            seconds = time.perf_counter() - t0
            updates_now = int(metrics["updates"][0])
            summary = logger.log_chunk(chunk, metrics, cfg.chunk_steps,
                                       updates_now - int(updates_before), seconds)
            updates_before = updates_now
            last = chunk == cfg.num_chunks - 1
            stopping = stop_after is not None and chunk + 1 - start >= stop_after
            every = cfg.checkpoint_every and (chunk + 1) % cfg.checkpoint_every == 0
            if last or every or stopping:
                ckpts.save(chunk, state, {"chunk": chunk, "env_steps": (chunk + 1) * cfg.chunk_steps,
                                          "config": cfg.to_dict(), "preset": preset},
                           params=state.agent.params)
            if stopping:
                break
    finally:
        logger.close()
        ckpts.close()
    return summary
