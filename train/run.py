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
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def train(cfg, out_dir, resume: bool = False, init_path=None, stop_after: int | None = None,
          preset: str = "", program=None) -> dict | None:
    """Run (or continue) training into `out_dir`; returns the last chunk's summary row."""
    import jax

    from train import checkpoint, loop, policies
    from train import run_log

    out = pathlib.Path(out_dir)
    lead = jax.process_index() == 0
    prog = program or loop.get_program(cfg, loop.make_mesh(cfg.seeds, cfg.num_envs))
    ckpts = checkpoint.Checkpoints(out, keep=cfg.keep_checkpoints)
    if resume:
        try:
            state, meta = ckpts.restore(prog.abstract_state())
        except checkpoint.NoCheckpoint as e:
            raise GTRLError(f"nothing to resume: {e}; start the run afresh instead") from None
        diffs = checkpoint.config_mismatch(meta["config"], cfg.to_dict())
        if diffs:
            raise GTRLError(f"checkpoint in {out} was written with another config "
                            f"({'; '.join(diffs[:3])}); start a new run folder")
        start = meta["chunk"] + 1
        if lead:
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": meta.get("preset")})
    else:
        init_params = None
        if init_path is not None:
            template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
            init_params = policies.load_pretrained(init_path, cfg.model, cfg.env, template)
        state = prog.init(init_params)
        start = 0
        if lead:
            out.mkdir(parents=True, exist_ok=True)
            _write_json_atomic(out / "config.json", {**cfg.to_dict(), "_preset": preset})
    if start >= cfg.num_chunks:
        print(f"gtrl train: {out} already finished {cfg.num_chunks} chunks "
              f"({cfg.num_chunks * cfg.chunk_steps} env steps); raise total_steps to go on")
        return None
    logger = run_log.RunLogger(out, cfg.num_chunks * cfg.chunk_steps, cfg.seeds,
                              start_chunk=start, start_steps=start * cfg.chunk_steps,
                              progress=cfg.progress and lead, enabled=lead)
    updates_before = loop.to_numpy(state.agent.updates).reshape(-1)[0] if resume else 0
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
