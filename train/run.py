"""The training run driver: a run folder from a config, chunk by chunk, resumable.

    summary = train(cfg, "runs/x")                     # new run folder
    cfg = resumed_config("runs/x", None, {"total_steps": 200_000}, {}, {})
    summary = train(cfg, "runs/x", resume=True)        # continue from the newest checkpoint

The folder holds config.json (the resolved TrainConfig), metrics.csv, metrics_per_seed.csv, tb/,
learning_curve.png (train/run_log.py) and checkpoints/ (train/checkpoint.py). Each chunk is one
compiled program (train/loop.py); Python only logs and checkpoints between chunks.

With cfg.eval_every = K, every K-th chunk is followed by an evaluation of every agent on the
fixed evaluation set (`evaluator`, passed in by the caller: train/ does not import eval/, see
eval/training_eval.py); its success rate goes into metrics.csv and TensorBoard, the best agent
so far is kept as RUN/best/policy.npz with RUN/best/best.json (which chunk, agent, success),
and cfg.stop_at_success ends the run, with a checkpoint, once the mean success reaches it.

A run never rewrites the record of what ran: a resume whose total_steps lies below what the
checkpoint did is refused (config.json unchanged); one whose total_steps the checkpoint already
covers says so and does nothing. A folder whose run stopped before its first checkpoint (a
crash, a full disk, Ctrl-C) starts afresh; what it logged is first moved to RUN/previous-start/.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import pathlib
import shutil
import signal
import socket
import sys
import threading
import time

import jax
import numpy as np

from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError
from gtrl_jax.export import export_policy
from train import (checkpoint, compile_cache, distributed, loop, policies, run_log,
                   train_config as tc)
from train.checkpoint import finished_checkpoints, unsealed_checkpoints


def resumed_config(out, preset: str | None, train_kw: dict, env_kw: dict, model_kw: dict):
    """The TrainConfig of the run in `out` with the allowed overrides (`checkpoint.
    RESUMABLE_CHANGES`) applied; GTRLError for anything else."""
    out = pathlib.Path(out)
    saved_path = out / "config.json"
    if not saved_path.is_file():
        raise GTRLError(f"{out} has no config.json; is it a run folder written by `gtrl train`?")
    try:
        saved = json.loads(saved_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise GTRLError(f"cannot read {saved_path} ({e})") from None
    saved_preset = saved.pop("_preset", None)
    base = tc.from_dict(saved)
    if preset is not None and preset != (saved_preset or preset):
        raise GTRLError(f"{out} was started from preset {saved_preset!r}, not {preset!r}")
    cfg = tc.build(base, train_kw, env_kw, model_kw)
    diffs = checkpoint.config_mismatch(base.to_dict(), cfg.to_dict())
    if diffs:
        raise GTRLError(f"a resumed run can only change {list(checkpoint.RESUMABLE_CHANGES)}; "
                        f"got {'; '.join(diffs)}")
    return cfg


def _write_json_atomic(path: pathlib.Path, obj) -> None:
    write_atomic(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def logged_chunks(out) -> int:
    """Rows of the run folder's metrics.csv (chunks that finished, checkpointed or not)."""
    path = pathlib.Path(out) / "metrics.csv"
    if not path.is_file():
        return 0
    with path.open() as f:
        return max(0, sum(1 for line in f if line.strip()) - 1)


def restartable(out) -> bool:
    """A run folder that may be started afresh in place: its run stopped before its first
    finished checkpoint (a bad start, a crash, a full disk, Ctrl-C during compile), so there is
    nothing to resume; `set_aside_previous_start` keeps what it logged."""
    out = pathlib.Path(out)
    return out.is_dir() and (out / "config.json").is_file() and not finished_checkpoints(out)


PREVIOUS_START = "previous-start"
# What a run writes into its folder besides config.json (which a new start rewrites).
_RUN_RECORDS = ("metrics.csv", "metrics_per_seed.csv", "tb", "learning_curve.png", "sweep.csv",
                "best", "checkpoints", "untrusted-checkpoints")


def _unused(path: pathlib.Path) -> pathlib.Path:
    """`path`, or path.1, path.2, ... : the first that does not exist."""
    n, candidate = 1, path
    while candidate.exists():
        candidate, n = path.with_name(f"{path.name}.{n}"), n + 1
    return candidate


def set_aside_previous_start(out) -> pathlib.Path | None:
    """Before a fresh start in a restartable folder: move what its earlier start left (logged
    chunks, unsealed checkpoints, best/) into RUN/previous-start/ (an older one stays, as
    previous-start.1, ...); None when it left nothing worth keeping."""
    out = pathlib.Path(out)
    if not (logged_chunks(out) or unsealed_checkpoints(out) or (out / "best").exists()):
        return None
    target = _unused(out / PREVIOUS_START)
    target.mkdir()
    if (out / "config.json").is_file():
        shutil.copy2(out / "config.json", target / "config.json")
    for name in _RUN_RECORDS:
        if (out / name).exists():
            shutil.move(out / name, target / name)
    return target


class RunLock:
    """An exclusive lock on a run folder: `RUN/.gtrl.lock` holds the owner's pid and host, and
    an flock that the kernel drops when the process ends, so a stale lock (a killed process)
    never blocks; a second live process on the same folder gets one GTRLError."""

    def __init__(self, out):
        self.path = pathlib.Path(out) / distributed.lock_name()
        self._fd = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            error = _in_use(self.path, fd)
            os.close(fd)
            raise error from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} on {socket.gethostname()} since "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc):
        os.close(self._fd)       # releases the flock; the file stays (harmless, reused)
        self._fd = None

    @classmethod
    def check(cls, out) -> None:
        """The GTRLError of a second process now, without taking the lock or creating anything:
        so that nothing about a folder in use is said (or done) before the refusal."""
        path = cls(out).path
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:          # no lock file (or not readable): the lock itself will tell
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
        except OSError:
            raise _in_use(path, fd) from None
        finally:
            os.close(fd)


def _in_use(path, fd) -> GTRLError:
    """The refusal for a run folder whose lock file `path` (open as `fd`) another process holds."""
    owner = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
    return GTRLError(f"run folder {path.parent} is in use by {owner}; wait for that run to end "
                     f"(or stop it) before starting or resuming this one")


class StopRequest:
    """Ctrl-C / SIGTERM during training set a flag instead of killing the process: the run
    finishes the chunk in progress (its state is donated to the compiled program, so there is
    nothing consistent to save before it returns), saves a checkpoint and stops. A second
    signal interrupts at once (KeyboardInterrupt), losing only the chunk in progress."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def _handle(self, signum, frame):
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name
        print(f"\ngtrl train: {self.signal}: stopping after this chunk with a checkpoint "
              f"(send it again to stop at once)", flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def checkpoint_config_diffs(saved: dict, cfg) -> list[str]:
    """What differs between a checkpoint's config and cfg; fields added to TrainConfig since
    the checkpoint was written count as their defaults (an older run folder still resumes)."""
    try:
        saved = tc.from_dict(saved).to_dict()
    except GTRLError:       # fields this version does not know: compared as saved
        pass
    return checkpoint.config_mismatch(saved, cfg.to_dict())


def check_resume_target(out, cfg, meta: dict) -> bool:
    """Whether a resume from checkpoint `meta` has chunks left to run for cfg.total_steps:
    False (after saying so) when the checkpoint covers them; GTRLError when total_steps lies
    below what the run already did (a run cannot be shortened)."""
    done_chunks, done_steps = meta["chunk"] + 1, meta["env_steps"]
    if cfg.num_chunks < done_chunks:
        raise GTRLError(f"total_steps {cfg.total_steps} ({cfg.num_chunks} chunk(s) of "
                        f"{cfg.chunk_steps}) is below what the run in {out} already did "
                        f"({done_chunks} chunk(s), {done_steps} env steps per agent): a run "
                        f"cannot be shortened; to go on pass --total-steps above {done_steps} "
                        f"(nothing was changed)")
    if cfg.num_chunks == done_chunks:
        print(f"gtrl train: {out} already finished {done_chunks} chunk(s) ({done_steps} env steps "
              f"per agent); nothing to do: raise --total-steps to go on")
        return False
    return True


def print_run_header(out, cfg, start: int, preset, resumed_from: int | None) -> None:
    """The run's first lines: what runs (new or resumed, how many chunks) and the resolved
    config (train_config.describe)."""
    source = f" (preset {preset})" if preset else ""
    what = (f"resuming {out} from checkpoint {resumed_from}" if resumed_from is not None
            else f"new run in {out}{source}")
    print(f"gtrl train: {what}: chunks {start}..{cfg.num_chunks - 1} of {cfg.num_chunks}, "
          f"{cfg.chunk_steps} env steps per agent each; config:\n{tc.describe(cfg)}", flush=True)
    for warning in tc.objective_warnings(cfg):
        print(f"gtrl train: warning: {warning}", flush=True)


def _compile_key(cfg) -> str:
    """What a first chunk's time depends on: the program, jax and the devices."""
    text = "|".join([loop.program_key(cfg), jax.__version__, jax.default_backend(),
                     str(jax.device_count())])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def announce_compile(prog, cfg) -> str | None:
    """Say that the first chunk compiles, with last time's duration when known (instead of a
    progress bar standing at 0 %); None when this process compiled the program already, else
    the key to record the first chunk's time under (train.compile_cache)."""
    if "chunk" in prog.compiled:
        return None
    key = _compile_key(cfg)
    last = compile_cache.first_chunk_estimate(key)
    detail = f" (first chunk, ≈ {last:.0f} s last time)" if last else " the first chunk"
    print(f"gtrl train: compiling{detail}…", flush=True)
    return key


def best_so_far(out) -> dict | None:
    """RUN/best/best.json (chunk, agent, success of the kept best policy), or None."""
    out = pathlib.Path(out)
    for folder in (out / "best", out / "best.old"):   # best.old: a swap cut off midway
        try:
            return json.loads((folder / "best.json").read_text())
        except (OSError, ValueError):
            continue
    return None


def keep_best(out, cfg, chunk: int, params, evaluation: list[dict]) -> dict | None:
    """Export the best agent of this evaluation (success, then return) to RUN/best/policy.npz,
    with RUN/best/best.json, if it beats the policy kept there; returns its record if so. The
    new folder replaces the old one by renames, so RUN/best is always one whole policy."""
    out = pathlib.Path(out)
    agent = max(range(len(evaluation)),
                key=lambda a: (evaluation[a]["success"], evaluation[a]["return"]))
    record = {"chunk": chunk, "env_steps": (chunk + 1) * cfg.chunk_steps, "agent": agent,
              "seed": cfg.seed + agent, "success": evaluation[agent]["success"],
              "return": evaluation[agent]["return"], "eval_seeds": cfg.eval_seeds,
              "eval_episodes": cfg.eval_episodes}
    old = best_so_far(out)
    if old is not None and (old["success"], old["return"]) >= (record["success"], record["return"]):
        return None
    staging = out / "best.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    agent_params = jax.tree_util.tree_map(lambda x: np.asarray(x)[agent], params)
    export_policy(agent_params, cfg.model, staging / "policy.npz", cfg.env,
                  source=f"{out} chunk {chunk} (agent {agent}, seed {cfg.seed + agent}, "
                         f"{record['env_steps']} env steps): evaluation success "
                         f"{record['success']:.3f} on {cfg.eval_seeds} x {cfg.eval_episodes} "
                         f"episodes of the fixed set")
    _write_json_atomic(staging / "best.json", record)
    final, previous = out / "best", out / "best.old"
    if final.exists():
        shutil.rmtree(previous, ignore_errors=True)
        final.rename(previous)
    staging.rename(final)
    shutil.rmtree(previous, ignore_errors=True)
    return record


def train(cfg, out_dir, resume: bool = False, init_path=None, stop_after: int | None = None,
          preset: str = "", program=None, deadline: float | None = None,
          evaluator=None) -> dict | None:
    """Run (or continue) training into `out_dir`; returns the last chunk's summary row, with
    "stopped_by" set when a signal or the `deadline` (a time.monotonic() value: no chunk
    starts after it) stopped the run early, after saving a checkpoint, and "reached_target"
    when cfg.stop_at_success did. `evaluator` (needed when cfg.eval_every > 0): params with a
    leading agent axis (numpy) -> per agent {"success", "return"} on the fixed evaluation set
    (eval.training_eval.fixed_set_evaluator(cfg))."""
    if cfg.eval_every and evaluator is None:
        raise GTRLError("eval_every needs an evaluator: pass evaluator="
                        "eval.training_eval.fixed_set_evaluator(cfg) to train()")
    out = pathlib.Path(out_dir)
    prog = program or loop.get_program(cfg, loop.make_mesh(cfg.seeds, cfg.num_envs))
    init_params = None
    if init_path is not None and not resume:     # checked before anything is created
        template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
        init_params = policies.load_pretrained(init_path, cfg.model, cfg.env, template)
    with RunLock(out):
        return _train_locked(cfg, out, prog, resume, init_params, init_path, stop_after, preset,
                             deadline, evaluator)


def _train_locked(cfg, out, prog, resume, init_params, init_path, stop_after, preset, deadline,
                  evaluator=None):
    lead = jax.process_index() == 0
    if resume:
        with checkpoint.Checkpoints(out, read_only=True) as ckpts:
            state, meta = ckpts.restore(prog.abstract_state())
        diffs = checkpoint_config_diffs(meta["config"], cfg)
        if diffs:
            raise GTRLError(f"checkpoint in {out} was written with another config "
                            f"({'; '.join(diffs[:3])}); start a new run folder")
        start = meta["chunk"] + 1
        if not check_resume_target(out, cfg, meta):
            return None
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": meta.get("preset")})
            print_run_header(out, cfg, start, meta.get("preset"), meta["chunk"])
    else:
        if lead and restartable(out):
            aside = set_aside_previous_start(out)
            kept = f" (what it logged is now in {aside})" if aside is not None else ""
            print(f"gtrl train: {out} holds a run that stopped before its first checkpoint, "
                  f"so nothing to resume; starting afresh in it{kept}", file=sys.stderr)
        state = prog.init(init_params)
        start = 0
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": preset})
            print_run_header(out, cfg, start, preset, None)
    hint = (f"the run started from the pre-trained weights in {init_path} (finite when "
            f"loaded): they may be far off this run's scale" if init_path else "")
    groups = run_log.sweep_groups(cfg) if cfg.sweep else None
    logger = run_log.RunLogger(out, cfg.num_chunks * cfg.chunk_steps, cfg.seeds,
                               start_chunk=start, start_steps=start * cfg.chunk_steps,
                               progress=cfg.progress and lead, enabled=lead, diverged_hint=hint,
                               groups=groups)
    logger.has_checkpoint = resume
    if cfg.sweep and lead:
        run_log.write_sweep_table(cfg, out / "sweep.csv")
    updates_before = loop.to_numpy(state.agent.updates).reshape(-1)[0] if resume else 0
    summary = None
    ckpts = checkpoint.Checkpoints(out, keep=cfg.keep_checkpoints)
    try:
        with StopRequest() as stop:
            for chunk in range(start, cfg.num_chunks):
                first = announce_compile(prog, cfg) if chunk == start and lead else None
                t0 = time.perf_counter()
                state, metrics = prog.run_chunk(state)
                seconds = time.perf_counter() - t0
                if first is not None:
                    compile_cache.record_first_chunk(first, seconds)
                evaluation = None
                if cfg.eval_every and (chunk + 1) % cfg.eval_every == 0:
                    logger.check(chunk, metrics)     # no evaluation of diverged weights
                    params = jax.tree_util.tree_map(loop.to_numpy, state.agent.params)
                    if lead and chunk + 1 - start <= cfg.eval_every:
                        print(f"gtrl train: evaluating every {cfg.eval_every} chunk(s) on "
                              f"{cfg.eval_seeds} x {cfg.eval_episodes} episodes of the fixed "
                              f"set (the first one compiles its rollout)…", flush=True)
                    evaluation = evaluator(params)
                updates_now = int(metrics["updates"][0])
                summary = logger.log_chunk(chunk, metrics, cfg.chunk_steps,
                                           updates_now - int(updates_before), seconds,
                                           evaluation=evaluation)
                updates_before = updates_now
                if evaluation is not None and lead:
                    keep_best(out, cfg, chunk, params, evaluation)
                reached = (evaluation is not None and cfg.stop_at_success is not None
                           and summary["eval_success"] >= cfg.stop_at_success)
                last = chunk == cfg.num_chunks - 1
                if deadline is not None and time.monotonic() > deadline and not stop.signal:
                    stop.signal = "time budget"
                if distributed.agree_any(stop.signal is not None) and stop.signal is None:
                    stop.signal = "another process's stop request"   # all save, all stop
                stopping = (stop_after is not None and chunk + 1 - start >= stop_after) \
                    or stop.signal is not None or reached
                every = cfg.checkpoint_every and (chunk + 1) % cfg.checkpoint_every == 0
                if last or every or stopping:
                    ckpts.save(chunk, state, {"chunk": chunk,
                                              "env_steps": (chunk + 1) * cfg.chunk_steps,
                                              "config": cfg.to_dict(), "preset": preset},
                               params=state.agent.params)
                    logger.has_checkpoint = True
                if stopping:
                    if stop.signal is not None:
                        summary = {**summary, "stopped_by": stop.signal, "chunk": chunk}
                    elif reached:
                        summary = {**summary, "reached_target": cfg.stop_at_success,
                                   "chunk": chunk}
                    break
    finally:
        logger.close()
        ckpts.close()
    if summary is not None and groups:
        summary = {**summary, "per_combination": run_log.by_group(logger.last_rows, groups)}
    return summary
