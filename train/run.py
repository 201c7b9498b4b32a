"""The training run driver: a run folder from a config, chunk by chunk, resumable.

    summary = train(cfg, "runs/x")                     # new run folder
    cfg = resumed_config("runs/x", None, {"total_steps": 200_000}, {}, {})
    summary = train(cfg, "runs/x", resume=True)        # continue from the newest checkpoint

The folder holds config.json (the resolved TrainConfig), metrics.csv, metrics_per_seed.csv, tb/,
learning_curve.png (train/run_log.py) and checkpoints/ (train/checkpoint.py). Each chunk is one
compiled program (train/loop.py); Python only logs and checkpoints between chunks.
"""
from __future__ import annotations

import json
import os
import pathlib
import time

from gtrl_common.errors import GTRLError


def resumed_config(out, preset: str | None, train_kw: dict, env_kw: dict, model_kw: dict):
    """The TrainConfig of the run in `out` with the allowed overrides (`checkpoint.
    RESUMABLE_CHANGES`) applied; GTRLError for anything else."""
    from train import checkpoint
    from train import train_config as tc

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
    from gtrl_common.atomic import write_atomic
    write_atomic(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def logged_chunks(out) -> int:
    """Rows of the run folder's metrics.csv (chunks that finished, checkpointed or not)."""
    path = pathlib.Path(out) / "metrics.csv"
    if not path.is_file():
        return 0
    with path.open() as f:
        return max(0, sum(1 for line in f if line.strip()) - 1)


def restartable(out) -> bool:
    """A run folder that may be started afresh in place: its run stopped before finishing a
    chunk (no checkpoint and no logged chunk: a bad start, a crash or Ctrl-C during compile)."""
    from train.checkpoint import finished_checkpoints
    out = pathlib.Path(out)
    return (out.is_dir() and (out / "config.json").is_file() and not finished_checkpoints(out)
            and logged_chunks(out) == 0)


class RunLock:
    """An exclusive lock on a run folder: `RUN/.gtrl.lock` holds the owner's pid and host, and
    an flock that the kernel drops when the process ends, so a stale lock (a killed process)
    never blocks; a second live process on the same folder gets one GTRLError."""

    def __init__(self, out):
        from train import distributed
        self.path = pathlib.Path(out) / distributed.lock_name()
        self._fd = None

    def __enter__(self):
        import fcntl
        import socket

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise GTRLError(f"run folder {self.path.parent} is in use by {owner}; wait for that "
                            f"run to end (or stop it) before starting or resuming this one") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} on {socket.gethostname()} since "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc):
        os.close(self._fd)       # releases the flock; the file stays (harmless, reused)
        self._fd = None


class StopRequest:
    """Ctrl-C / SIGTERM during training set a flag instead of killing the process: the run
    finishes the chunk in progress (its state is donated to the compiled program, so there is
    nothing consistent to save before it returns), saves a checkpoint and stops. A second
    signal interrupts at once (KeyboardInterrupt), losing only the chunk in progress."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def _handle(self, signum, frame):
        import signal
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name
        print(f"\ngtrl train: {self.signal}: stopping after this chunk with a checkpoint "
              f"(send it again to stop at once)", flush=True)

    def __enter__(self):
        import signal
        import threading
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        import signal
        for sig, old in self._old.items():
            signal.signal(sig, old)


def checkpoint_config_diffs(saved: dict, cfg) -> list[str]:
    """What differs between a checkpoint's config and cfg; fields added to TrainConfig since
    the checkpoint was written count as their defaults (an older run folder still resumes)."""
    from train import checkpoint
    from train import train_config as tc

    try:
        saved = tc.from_dict(saved).to_dict()
    except GTRLError:       # fields this version does not know: compared as saved
        pass
    return checkpoint.config_mismatch(saved, cfg.to_dict())


def train(cfg, out_dir, resume: bool = False, init_path=None, stop_after: int | None = None,
          preset: str = "", program=None, deadline: float | None = None) -> dict | None:
    """Run (or continue) training into `out_dir`; returns the last chunk's summary row, with
    "stopped_by" set when a signal or the `deadline` (a time.monotonic() value: no chunk
    starts after it) stopped the run early, after saving a checkpoint."""
    import jax

    from train import loop, policies

    out = pathlib.Path(out_dir)
    prog = program or loop.get_program(cfg, loop.make_mesh(cfg.seeds, cfg.num_envs))
    init_params = None
    if init_path is not None and not resume:     # checked before anything is created
        template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
        init_params = policies.load_pretrained(init_path, cfg.model, cfg.env, template)
    with RunLock(out):
        return _train_locked(cfg, out, prog, resume, init_params, init_path, stop_after, preset,
                             deadline)


def _train_locked(cfg, out, prog, resume, init_params, init_path, stop_after, preset, deadline):
    import jax

    from train import checkpoint, distributed, loop
    from train import run_log

    lead = jax.process_index() == 0
    if resume:
        with checkpoint.Checkpoints(out, read_only=True) as ckpts:
            state, meta = ckpts.restore(prog.abstract_state())
        diffs = checkpoint_config_diffs(meta["config"], cfg)
        if diffs:
            raise GTRLError(f"checkpoint in {out} was written with another config "
                            f"({'; '.join(diffs[:3])}); start a new run folder")
        start = meta["chunk"] + 1
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": meta.get("preset")})
    else:
        state = prog.init(init_params)
        start = 0
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": preset})
    if start >= cfg.num_chunks:
        print(f"gtrl train: {out} already finished {cfg.num_chunks} chunks "
              f"({cfg.num_chunks * cfg.chunk_steps} env steps); raise total_steps to go on")
        return None
    hint = (f"the run started from the pre-trained weights in {init_path} (finite when "
            f"loaded): they may be far off this run's scale" if init_path else "")
    groups = run_log.sweep_groups(cfg) if cfg.sweep else None
    logger = run_log.RunLogger(out, cfg.num_chunks * cfg.chunk_steps, cfg.seeds,
                               start_chunk=start, start_steps=start * cfg.chunk_steps,
                               progress=cfg.progress and lead, enabled=lead, diverged_hint=hint,
                               groups=groups)
    if cfg.sweep and lead:
        run_log.write_sweep_table(cfg, out / "sweep.csv")
    updates_before = loop.to_numpy(state.agent.updates).reshape(-1)[0] if resume else 0
    summary = None
    ckpts = checkpoint.Checkpoints(out, keep=cfg.keep_checkpoints)
    try:
        with StopRequest() as stop:
            for chunk in range(start, cfg.num_chunks):
                t0 = time.perf_counter()
                state, metrics = prog.run_chunk(state)
                seconds = time.perf_counter() - t0
                updates_now = int(metrics["updates"][0])
                summary = logger.log_chunk(chunk, metrics, cfg.chunk_steps,
                                           updates_now - int(updates_before), seconds)
                updates_before = updates_now
                last = chunk == cfg.num_chunks - 1
                if deadline is not None and time.monotonic() > deadline and not stop.signal:
                    stop.signal = "time budget"
                if distributed.agree_any(stop.signal is not None) and stop.signal is None:
                    stop.signal = "another process's stop request"   # all save, all stop
                stopping = (stop_after is not None and chunk + 1 - start >= stop_after) \
                    or stop.signal is not None
                every = cfg.checkpoint_every and (chunk + 1) % cfg.checkpoint_every == 0
                if last or every or stopping:
                    ckpts.save(chunk, state, {"chunk": chunk,
                                              "env_steps": (chunk + 1) * cfg.chunk_steps,
                                              "config": cfg.to_dict(), "preset": preset},
                               params=state.agent.params)
                if stopping:
                    if stop.signal is not None:
                        summary = {**summary, "stopped_by": stop.signal, "chunk": chunk}
                    break
    finally:
        logger.close()
        ckpts.close()
    if summary is not None and groups:
        summary = {**summary, "per_combination": run_log.by_group(logger.last_rows, groups)}
    return summary
