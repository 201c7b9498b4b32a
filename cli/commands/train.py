"""`gtrl train`: train GoT-SAC agents (vmapped seeds) into a run folder, resumable.

    gtrl train --preset paper --out runs/paper --seeds 5
    gtrl train --preset smoke --out /tmp/smoke --env.image-width 32 --model.blocks 2 --sac.actor-lr 3e-4
    gtrl train --out runs/paper --resume [--total-steps 200000]
    gtrl train --preset paper --out runs/ft --init pretrained.npz   # DIL encoder + actor
    gtrl train --preset demo --out runs/dr --randomize --env.randomization.hue 0.15  # domain randomisation
    gtrl train --preset fast --out runs/lr --seeds 8 --sweep actor_lr=1e-3,3e-4 critic_lr=1e-3,3e-4
        # 4 learning-rate combinations x 2 agents in one vmapped program (RUN/sweep.csv)
    gtrl train --preset demo --out x --print-config > demo.json   # edit it, then
    gtrl train --config demo.json --out runs/d --seed 3           # flags override the file
    gtrl train --preset demo --out runs/e --eval-every 5 --stop-at-success 0.9
        # evaluate on the fixed set every 5 chunks, keep the best as RUN/best/policy.npz
    gtrl train --preset smoke --out runs/mp --seeds 2 --coordinator 127.0.0.1:7777 \
        --num-processes 2 --process-id 0      # and --process-id 1 in a second shell

RUN/ holds config.json (the resolved TrainConfig), metrics.csv, metrics_per_seed.csv, tb/,
learning_curve.png and checkpoints/ (see train/run.py, train/run_log.py, train/checkpoint.py).
"""
from __future__ import annotations

import json
import os
import pathlib
import sys

from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from gtrl_jax.model_config import ModelConfig

NAME = "train"
HELP = "Train GoT-SAC agents (one compiled, vmapped run over seeds) into a run folder"


def add_arguments(parser) -> None:
    from envs.env_config import EnvConfig
    from train.train_config import PRESETS, TrainConfig

    parser.add_argument("--preset", default=None,
                        help=f"starting configuration: one of {sorted(PRESETS)} (default paper; "
                             f"with --resume the run's own config)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="starting configuration from a JSON file as --print-config writes "
                             "it (or a run's config.json); flags override it; not with --preset")
    parser.add_argument("--out", required=True, help="run folder to create (or to resume)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its newest checkpoint")
    parser.add_argument("--init", default=None, metavar="PATH",
                        help="pre-trained encoder + actor: a policy export .npz (gtrl export / "
                             "imitation pre-training) whose model config matches this run's")
    parser.add_argument("--stop-after", type=int, default=None, metavar="CHUNKS",
                        help="stop after this many chunks (the run stays resumable)")
    parser.add_argument("--randomize", nargs="?", const="training", default=None,
                        choices=("training", "held-out"),
                        help="domain randomisation with envs/randomization.py's training (or "
                             "held-out) ranges; --env.randomization.* flags override single ranges")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved configuration (preset + flags) as JSON and exit "
                             "without creating anything")
    parser.add_argument("--distributed", action="store_true",
                        help="multi-process training (one process per host or device, the same "
                             "command in each): seeds (else envs) sharded over the devices of all "
                             "processes; the processes find each other through --coordinator/"
                             "--num-processes/--process-id or the cluster's variables (SLURM, "
                             "Open MPI, TPU); see train/distributed.py")
    parser.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                        help="(implies --distributed) address of process 0 and a free port on it")
    parser.add_argument("--num-processes", type=int, default=None, metavar="N",
                        help="(implies --distributed) processes of the run")
    parser.add_argument("--process-id", type=int, default=None, metavar="I",
                        help="(implies --distributed) this process's number, 0..N-1")
    parser.add_argument("--heartbeat-timeout", type=int, default=100, metavar="SECONDS",
                        help="multi-process: a process whose heartbeats stop this long (a lost "
                             "host) counts as dead and stops the others (a process that exits "
                             "is noticed at once)")
    dataclass_flags.add_arguments(parser, TrainConfig, skip=("env", "model"))
    dataclass_flags.add_arguments(parser, EnvConfig, prefix="env.")
    dataclass_flags.add_arguments(parser, ModelConfig, prefix="model.")


def resolve(args):
    """(TrainConfig, resume?) from the flags; validates paths and overrides."""
    from envs.env_config import EnvConfig
    from train import run as run_lib
    from train import train_config as tc

    out = pathlib.Path(args.out)
    train_kw = dataclass_flags.overrides(args, tc.TrainConfig, skip=("env", "model"))
    env_kw = dataclass_flags.overrides(args, EnvConfig, prefix="env.")
    if getattr(args, "randomize", None):
        from envs.randomization import ranges
        env_kw = {**ranges(args.randomize), **env_kw}
    model_kw = dataclass_flags.overrides(args, ModelConfig, prefix="model.")
    swept = sorted(n for n in tc.parse_sweep(train_kw.get("sweep", ())) if f"sac.{n}" in train_kw)
    if swept:
        raise GTRLError(f"--sac.{swept[0].replace('_', '-')} and --sweep {swept[0]}=... both "
                        f"set sac.{swept[0]}: keep one (the sweep gives each agent its value)")
    if out.is_dir() and not getattr(args, "print_config", False) and not _multi(args):
        # a folder in use: refused before anything is said (a multi-process job's processes
        # each take their own lock once jax.distributed knows their index: train.run.RunLock)
        run_lib.RunLock.check(out)
    config_file = getattr(args, "config", None)
    if config_file is not None and (args.resume or args.preset is not None):
        raise GTRLError("--config gives a new run's starting configuration: not with "
                        + ("--resume (a resumed run keeps its own config.json)" if args.resume
                           else "--preset (keep one)"))
    if args.resume:
        if args.init:
            raise GTRLError("--init only applies to a new run; --resume continues from the "
                            "run's checkpoint")
        if run_lib.restartable(out):
            raise GTRLError(f"--resume: nothing to resume in {out}: its run stopped before its "
                            f"first checkpoint; run the same command without --resume to start "
                            f"it afresh in that folder")
        try:
            return run_lib.resumed_config(out, args.preset, train_kw, env_kw, model_kw), True
        except GTRLError as e:
            raise GTRLError(f"--resume: {e}") from None
    if run_lib.restartable(out):
        if getattr(args, "print_config", False):      # (else train says so, once it holds the lock)
            print(f"gtrl train: {out} holds a run that stopped before its first checkpoint: "
                  f"a run would start afresh in it", file=sys.stderr)
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise GTRLError(f"--out {out} already exists and is not empty; pass --resume to "
                        f"continue that run or choose a new folder")
    if args.init is not None and not os.path.isfile(args.init):
        raise GTRLError(f"--init file {args.init!r} does not exist")
    if args.stop_after is not None and args.stop_after < 1:
        raise GTRLError(f"--stop-after must be >= 1, got {args.stop_after}")
    if config_file is not None:
        base, in_file = tc.from_file(config_file)
    else:
        base, in_file = tc.preset(args.preset or "paper"), set()
    cfg = tc.build(base, train_kw, env_kw, model_kw)
    if args.init is not None:
        hot = tc.hot_start(cfg, {**dict.fromkeys(in_file), **train_kw})
        value = tc.field_value
        changed = [f"{k} {value(cfg, k)} -> {value(hot, k)}" for k in tc.HOT_START
                   if value(cfg, k) != value(hot, k)]
        if changed and not getattr(args, "print_config", False):
            print(f"gtrl train: --init: hot start from the pre-trained policy: "
                  f"{', '.join(changed)} (set these flags to override)")
        cfg = hot
    return cfg, False


def _multi(args) -> bool:
    """Whether this is one process of a multi-process job (jax.distributed)."""
    return bool(getattr(args, "distributed", False)) or any(
        getattr(args, k, None) is not None for k in ("coordinator", "num_processes", "process_id"))


def run(args) -> int:
    from train import distributed

    multi = _multi(args)
    if multi and not args.print_config and not os.environ.get(distributed.CHILD_ENV):
        return distributed.supervise(args.argv)     # the training runs in a child
    cfg, resume = resolve(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=1))
        return 0
    import signal
    if hasattr(signal, "SIGXFSZ"):      # a file-size limit (ulimit -f): a write fails with
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # EFBIG (one error line), no kill
    if not multi:
        return _train(args, cfg, resume)
    distributed.watch_parent()
    distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                           heartbeat_timeout=args.heartbeat_timeout)
    try:
        return _train(args, cfg, resume, lead=distributed.is_lead())
    except (GTRLError, OSError, KeyboardInterrupt) as e:
        code = 2 if isinstance(e, GTRLError) else 130 if isinstance(e, KeyboardInterrupt) else 1
        print(f"gtrl train: error: process {distributed.process_index()}: "
              f"{e if str(e) else type(e).__name__}", file=sys.stderr)
        distributed.exit_now(code)       # the others see a dead process and stop
    except Exception as e:  # noqa: BLE001 - e.g. a collective whose peer is gone
        distributed.lost_peer(e)


def _train(args, cfg, resume, lead: bool = True) -> int:
    from train.run import train

    evaluator = None
    if cfg.eval_every:
        from eval.training_eval import fixed_set_evaluator
        evaluator = fixed_set_evaluator(cfg)
    preset = None if args.config is not None else (args.preset or "paper")
    summary = train(cfg, args.out, resume=resume, init_path=args.init,
                    stop_after=args.stop_after, preset=preset, evaluator=evaluator)
    if not lead:             # process 0 reports for a multi-process run
        return 130 if summary and "stopped_by" in summary else 0
    if summary and "stopped_by" in summary:
        print(f"gtrl train: {summary['stopped_by']}: stopped after chunk {summary['chunk']} with "
              f"a checkpoint; continue with `gtrl train --out {args.out} --resume`",
              file=sys.stderr)
        return 130
    if summary and "reached_target" in summary:
        print(f"gtrl train: evaluation success {summary['eval_success']:.2f} reached "
              f"--stop-at-success {summary['reached_target']:g} after chunk {summary['chunk']}: "
              f"stopped with a checkpoint")
    if cfg.eval_every:
        from train.run import best_so_far
        best = best_so_far(args.out)
        if best is not None:
            print(f"gtrl train: best policy: {pathlib.Path(args.out) / 'best' / 'policy.npz'} "
                  f"(chunk {best['chunk']}, agent {best['agent']}, evaluation success "
                  f"{best['success']:.2f})")
    if summary:
        print(f"gtrl train: {args.out}: {summary['env_steps']} env steps/agent, return "
              f"{summary['return']:.1f} ± {summary['return_std']:.1f}, success "
              f"{summary['success_rate']:.2f} (last chunk, mean ± std over {cfg.seeds} seed(s))")
        for g in summary.get("per_combination", ()):
            print(f"  {g['label']}: return {g['return']:.1f}, success {g['success_rate']:.2f} "
                  f"(last chunk, mean of {g['agents']} agent(s))")
    return 0
