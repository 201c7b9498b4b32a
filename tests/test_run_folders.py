"""Run folders survive what users do to them: a failed start, two processes, Ctrl-C/SIGTERM,
flipped bytes in a checkpoint, a full disk; every failure is one line, never a traceback."""
import csv
import errno
import json
import math
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from gtrl_common.errors import GTRLError
from gtrl_jax.runtime import policy_file
from cli import main as cli
from train import checkpoint, run, run_log

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMOKE = ["train", "--preset", "smoke", "--no-progress"]


def _one_line(capsys, message):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err, err
    return err


def _interrupted_folder(tmp_path):
    """What a run killed during its first compile leaves: config.json, an empty checkpoints/."""
    out = tmp_path / "r"
    (out / "checkpoints").mkdir(parents=True)
    (out / "config.json").write_text("{}")
    return out


@pytest.mark.slow
def test_bad_init_creates_nothing(tmp_path, capsys, smoke_run_dir):
    out = tmp_path / "r"
    bad = tmp_path / "nan.npz"
    from train.policies import export_agent
    export_agent(smoke_run_dir["dir"], None, 0, tmp_path / "good.npz")
    meta, arrays = policy_file.read(tmp_path / "good.npz")
    arrays["actor/mean/bias"] = np.full_like(arrays["actor/mean/bias"], np.nan)
    np.savez(bad, **arrays, **{policy_file.META_KEY: np.frombuffer(json.dumps(meta).encode(), np.uint8)})
    assert cli.main([*SMOKE, "--out", str(out), "--init", str(bad)]) == 2
    _one_line(capsys, "NaN or inf")
    assert not out.exists()


def test_a_folder_that_stopped_before_its_first_checkpoint_restarts(tmp_path, capsys):
    out = _interrupted_folder(tmp_path)
    assert run.restartable(out)
    assert cli.main([*SMOKE, "--out", str(out), "--resume"]) == 2
    _one_line(capsys, "without --resume to start it afresh")
    assert cli.main([*SMOKE, "--out", str(out), "--print-config"]) == 0
    assert "would start afresh in it" in capsys.readouterr().err
    # logged chunks without a checkpoint (a crash, a full disk before the first save): still
    # restartable, and what they logged is set aside, not deleted
    (out / "metrics.csv").write_text("chunk,env_steps\n0,100\n")
    (out / "checkpoints" / "0").mkdir()          # committed by orbax, never sealed
    assert run.restartable(out)
    assert cli.main([*SMOKE, "--out", str(out), "--print-config"]) == 0
    aside = run.set_aside_previous_start(out)
    assert aside == out / run.PREVIOUS_START
    assert (aside / "metrics.csv").read_text() == "chunk,env_steps\n0,100\n"
    assert (aside / "checkpoints" / "0").is_dir() and (aside / "config.json").is_file()
    assert not (out / "metrics.csv").exists() and not (out / "checkpoints").exists()
    (out / "metrics.csv").write_text("chunk,env_steps\n0,100\n")
    assert run.set_aside_previous_start(out) == out / (run.PREVIOUS_START + ".1")   # keeps both
    assert run.set_aside_previous_start(out) is None                               # nothing left


def test_a_folder_in_use_is_refused_before_anything_is_said(tmp_path, capsys):
    out = _interrupted_folder(tmp_path)        # its first run still compiling, say
    with run.RunLock(out):
        assert cli.main([*SMOKE, "--out", str(out)]) == 2
        err = _one_line(capsys, f"in use by process {os.getpid()}")
        assert "afresh" not in err
        assert cli.main([*SMOKE, "--out", str(out), "--resume"]) == 2
        _one_line(capsys, "in use by")
    assert cli.main([*SMOKE, "--out", str(out), "--print-config"]) == 0    # the lock is gone


@pytest.mark.slow
def test_a_full_disk_before_the_first_checkpoint_is_no_dead_end(tmp_path, capsys, monkeypatch,
                                                                 smoke_run_dir):
    out = tmp_path / "r"
    argv = [*SMOKE, "--seeds", "2", "--out", str(out)]      # the session's compiled program
    # the disk fills up while the first checkpoint's checksums are written ...
    def full(step_dir):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(checkpoint, "write_checksums", full)
    assert cli.main(argv) == 1
    err = _one_line(capsys, "No space left on device")
    assert "intact" not in err and "again (without --resume) to start afresh" in err
    assert not list((out / "checkpoints").iterdir())       # no unsealed checkpoint left
    monkeypatch.undo()
    # ... or is found full by the space check before orbax writes anything
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: shutil._ntuple_diskusage(10 << 30, 10 << 30, 1 << 20))
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "no space left for a checkpoint" in err and "intact" not in err
    assert "start afresh" in err.splitlines()[-1] and "Traceback" not in err
    monkeypatch.undo()
    # --resume says there is nothing to resume; the same command starts afresh
    assert cli.main([*SMOKE, "--out", str(out), "--resume"]) == 2
    _one_line(capsys, "without --resume to start it afresh")
    assert cli.main(argv) == 0
    assert checkpoint.finished_checkpoints(out) == [0, 1]
    assert run_log.read_csv(out / run.PREVIOUS_START / "metrics.csv")[0]["chunk"] == 0
    assert "starting afresh in it" in capsys.readouterr().err


@pytest.mark.slow
def test_a_checkpoint_without_its_checksum_file_is_not_used(tmp_path, capsys, smoke_run_dir):
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    # a kill between orbax's commit and the checksum write leaves this (or the file removed)
    (out / "checkpoints" / "1" / checkpoint.CHECKSUMS).unlink()
    assert checkpoint.finished_checkpoints(out) == [0]
    with pytest.raises(GTRLError, match="cannot be verified and is not used; use checkpoint 0"):
        checkpoint.Checkpoints(out, read_only=True).restore_params(1)
    # resume falls back to checkpoint 0 (saying so), redoes chunk 1, keeps the unsealed one
    assert cli.main(["train", "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "not used; using checkpoint 0" in err and "Traceback" not in err
    assert (out / "untrusted-checkpoints" / "1" / "state").is_dir()
    assert checkpoint.finished_checkpoints(out) == [0, 1]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("steps_per_s", "updates_per_s", "wall_s")}
                          for r in rows]
    assert strip(run_log.read_csv(out / "metrics.csv")) == \
        strip(run_log.read_csv(smoke_run_dir["dir"] / "metrics.csv"))     # chunk 1 redone alike
    # no sealed checkpoint at all: nothing to resume, a fresh start is accepted
    for step in (out / "checkpoints").iterdir():
        (step / checkpoint.CHECKSUMS).unlink()
    assert run.restartable(out)
    assert cli.main(["train", "--out", str(out), "--resume"]) == 2
    _one_line(capsys, "without --resume to start it afresh")
    assert cli.main(["export", "--run", str(out), "--out", str(tmp_path / "p.npz")]) == 2
    _one_line(capsys, "cannot be verified")


@pytest.mark.slow
def test_resume_never_shortens_a_run_nor_rewrites_its_config(tmp_path, capsys, smoke_run_dir):
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    before = (out / "config.json").read_text()
    assert cli.main(["train", "--out", str(out), "--resume", "--total-steps", "100"]) == 2
    _one_line(capsys, "below what the run in")
    assert (out / "config.json").read_text() == before
    assert cli.main(["train", "--out", str(out), "--resume", "--total-steps", "150"]) == 0
    assert "already finished 2 chunk(s) (200 env steps per agent)" in capsys.readouterr().out
    assert (out / "config.json").read_text() == before


@pytest.mark.slow
def test_resume_with_metrics_missing_rebuilds_or_says_what_is_lost(tmp_path, capsys,
                                                                   smoke_run_dir):
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("steps_per_s", "updates_per_s", "wall_s")}
                          for r in rows]
    original = strip(run_log.read_csv(smoke_run_dir["dir"] / "metrics.csv"))
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    (out / "metrics.csv").unlink()             # rebuilt from metrics_per_seed.csv
    assert cli.main(["train", "--out", str(out), "--resume", "--total-steps", "300"]) == 0
    err = capsys.readouterr().err
    assert "metrics.csv was missing: rebuilt its rows of chunks 0..1" in err
    rows = run_log.read_csv(out / "metrics.csv")
    assert [r["chunk"] for r in rows] == [0, 1, 2] and strip(rows[:2]) == original
    assert not (out / run_log.INCOMPLETE).exists()
    out = tmp_path / "r2"                      # both gone: not pretended complete
    shutil.copytree(smoke_run_dir["dir"], out)
    (out / "metrics.csv").unlink()
    (out / "metrics_per_seed.csv").unlink()
    assert cli.main(["train", "--out", str(out), "--resume", "--total-steps", "300"]) == 0
    err = capsys.readouterr().err
    assert "metrics.csv is missing: its rows of chunks 0..1 are lost" in err
    assert [r["chunk"] for r in run_log.read_csv(out / "metrics.csv")] == [2]
    assert "rows of chunks 0..1 lost" in (out / run_log.INCOMPLETE).read_text()


@pytest.mark.slow
def test_a_file_size_limit_is_one_line(tmp_path):
    out = tmp_path / "r"
    # RLIMIT_FSIZE below the smoke checkpoint's largest file, set in the child before it execs
    # the CLI (as `ulimit -f 64` would; a preexec_fn would fork this multithreaded process)
    limited = ("import os, resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536)); "
               "os.execv(sys.executable, [sys.executable, '-m', 'cli', *sys.argv[1:]])")
    proc = subprocess.run([sys.executable, "-c", limited, *SMOKE, "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "GTRL_COMPILE_CACHE": "off"})
    assert proc.returncode == 1, proc.stderr[-3000:]
    # known and not ours: tensorstore's threads, finishing writes after orbax closed the failed
    # save's event loop, sometimes print this traceback (from native code) before our line
    closed_loop = re.compile(r"Traceback \(most recent call last\):\n"
                             r"  File \"[^\"]*asyncio/base_events\.py\", line \d+, in call_soon_threadsafe\n"
                             r"    self\._check_closed\(\)\n"
                             r"  File \"[^\"]*asyncio/base_events\.py\", line \d+, in _check_closed\n"
                             r"    raise RuntimeError\('Event loop is closed'\)\n"
                             r"RuntimeError: Event loop is closed\n")
    lines = closed_loop.sub("", proc.stderr).strip().splitlines()
    assert len(lines) == 1 and "File too large" in lines[0], proc.stderr[:4000]
    # which checkpoint first outgrows the limit depends on how well its arrays compress: the one
    # line names the way on either way (afresh when none was kept, else resume from the last)
    kept = re.search(r"checkpoint (\d+) is intact: continue with `gtrl train --out .* --resume`", lines[0])
    assert kept or "start afresh" in lines[0], lines[0]
    if kept:
        assert (out / "checkpoints" / kept.group(1)).is_dir()
    # the run said what it runs and that it compiles (no progress bar at 0 %)
    assert "config:" in proc.stdout and "compiling" in proc.stdout


def test_export_and_eval_of_a_folder_without_checkpoint_say_so(tmp_path, capsys):
    out = _interrupted_folder(tmp_path)
    shutil.rmtree(out / "checkpoints")
    for argv in (["export", "--run", str(out), "--out", str(tmp_path / "p.npz")],
                 ["eval", "--run", str(out)]):
        assert cli.main(argv) == 2
        err = _one_line(capsys, "stopped before the first one was saved")
        assert "--resume" not in err


@pytest.mark.slow
def test_second_process_on_a_run_folder_is_refused(tmp_path, capsys, smoke_run_dir):
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    with run.RunLock(out):                     # as if another `gtrl train` held the folder
        assert cli.main([*SMOKE, "--out", str(out), "--resume", "--total-steps", "300"]) == 2
        _one_line(capsys, f"process {os.getpid()}")
    # a stale lock (its process is gone: no flock held) does not block
    (out / ".gtrl.lock").write_text("process 999999 on elsewhere since long ago\n")
    with run.RunLock(out):
        pass


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_says_resume(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "cli", *SMOKE, "--out", str(out), "--total-steps",
           "100000", "--checkpoint-every", "1000"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    deadline = time.time() + 300
    while run.logged_chunks(out) < 1 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    assert checkpoint.finished_checkpoints(out)
    resumed = subprocess.run([sys.executable, "-m", "cli", "train", "--out", str(out),
                              "--resume", "--total-steps", str(100 * (max(
                                  checkpoint.finished_checkpoints(out)) + 2))],
                             cwd=ROOT, capture_output=True, text=True,
                             env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert resumed.returncode == 0, resumed.stderr


@pytest.mark.slow
def test_flipped_bytes_in_a_checkpoint_are_detected(tmp_path, capsys, smoke_run_dir):
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    newest = max(checkpoint.finished_checkpoints(out))
    step = out / "checkpoints" / str(newest)
    assert (step / checkpoint.CHECKSUMS).is_file()
    largest = max((p for p in (step / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0x5A for b in data[middle:middle + 64])
    largest.write_bytes(bytes(data))            # same size, different bytes
    assert cli.main(["train", "--out", str(out), "--resume", "--total-steps", "300"]) == 2
    err = _one_line(capsys, "is corrupt")
    assert f"resume from checkpoint {newest - 1}" in err
    # evaluation reads the params item only, which is intact
    assert checkpoint.verify_checksums(step, ("params", "meta")) is None


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch, smoke_run_dir):
    out = tmp_path / "r"
    shutil.copytree(smoke_run_dir["dir"], out)
    # 1 MB free: less than the next checkpoint needs (a real full disk, where one can be
    # mounted, gives the same: the space check runs before orbax writes anything)
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: shutil._ntuple_diskusage(10 << 30, 10 << 30, 1 << 20))
    code = cli.main(["train", "--out", str(out), "--resume", "--total-steps", "300"])
    assert code == 1
    _one_line(capsys, "no space left for a checkpoint")
    assert checkpoint.finished_checkpoints(out) == checkpoint.finished_checkpoints(smoke_run_dir["dir"])
    assert not list((out / "checkpoints").glob("*tmp*"))


@pytest.mark.slow
def test_one_line_errors_for_export_and_unknown_flags(tmp_path, capsys, smoke_run_dir):
    folder = tmp_path / "x.npz"
    folder.mkdir()
    assert cli.main(["export", "--run", str(smoke_run_dir["dir"]), "--out", str(folder)]) == 2
    _one_line(capsys, "is a folder")
    with pytest.raises(SystemExit) as exc:
        cli.main(["export", "--run", str(smoke_run_dir["dir"]), "--out", "p.npz", "--no-such-flag"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "gtrl export: error: unrecognized arguments: --no-such-flag" in err
    assert "usage:" not in err and len(err.strip().splitlines()) == 1


def test_divergence_message_blames_the_init_file_when_there_is_one():
    metrics = {"critic_loss": np.array([np.nan]), "actor_loss": np.array([0.0]),
               "alpha_loss": np.array([0.0])}
    with pytest.raises(run_log.TrainingDiverged, match="Lower the learning rates"):
        run_log.check_finite(0, metrics)
    with pytest.raises(run_log.TrainingDiverged, match="pre-trained weights in p.npz"):
        run_log.check_finite(0, metrics, "the run started from the pre-trained weights in p.npz")


def test_divergence_message_of_a_sweep_names_the_combination():
    metrics = {"critic_loss": np.array([0.0, np.inf]), "actor_loss": np.array([0.0, 0.0]),
               "alpha_loss": np.array([0.0, 0.0])}
    with pytest.raises(run_log.TrainingDiverged,
                       match=r"seed\(s\) \[1\]: actor_lr=0.01\).*start a new run without"):
        run_log.check_finite(3, metrics, combos={0: "actor_lr=0.001", 1: "actor_lr=0.01"})


def test_the_compile_line_says_how_long_the_first_chunk_took_last_time(tmp_path, monkeypatch,
                                                                       capsys):
    from train import compile_cache
    from train import train_config as tc
    monkeypatch.setenv("GTRL_COMPILE_CACHE", str(tmp_path))
    prog, cfg = types.SimpleNamespace(compiled={}), tc.preset("smoke")
    key = run.announce_compile(prog, cfg)
    assert capsys.readouterr().out == "gtrl train: compiling the first chunk…\n"
    compile_cache.record_first_chunk(key, 41.7)
    assert run.announce_compile(prog, cfg) == key
    assert capsys.readouterr().out == "gtrl train: compiling (first chunk, ≈ 42 s last time)…\n"
    other = tc.build(cfg, {"batch_size": 8})          # another program: no estimate of its own
    run.announce_compile(prog, other)
    assert "≈" not in capsys.readouterr().out
    prog.compiled["chunk"] = object()                 # compiled in this process already
    assert run.announce_compile(prog, cfg) is None and capsys.readouterr().out == ""


def _fake_metrics(seeds=1):
    one = np.ones(seeds)
    return {"episodes": 2 * one, "return_sum": -10 * one, "success": one, "collision": one * 0,
            "timeout": one, "length_sum": 40 * one, "path_sum": 12 * one, "env_steps": 100 * one,
            **{k: 0.5 * one for k in ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q",
                                      "entropy")}}


def test_path_length_is_logged_and_older_folders_go_on_under_the_new_header(tmp_path):
    """path_length: metres driven per ended episode (path_sum / episodes), per seed and as the
    seeds' mean; a folder logged before the column existed is rebuilt and continued with it."""
    logger = run_log.RunLogger(tmp_path / "new", 300, 2, progress=False, tensorboard=False)
    m = {**_fake_metrics(2), "episodes": np.array([2.0, 0.0]), "path_sum": np.array([7.0, 0.0])}
    assert logger.log_chunk(0, m, 100, 100, 1.0)["path_length"] == 3.5    # seed 1 ended none
    logger.close()
    per_seed = run_log.read_csv(tmp_path / "new" / "metrics_per_seed.csv")
    assert per_seed[0]["path_length"] == 3.5 and np.isnan(per_seed[1]["path_length"])
    assert run_log.read_csv(tmp_path / "new" / "metrics.csv")[0]["path_length"] == 3.5

    old = tmp_path / "old"                       # per-seed rows without the column, no metrics.csv
    old.mkdir()
    columns = [c for c in run_log.SEED_COLUMNS if c != "path_length"]
    with (old / "metrics_per_seed.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerow({c: 1 for c in columns} | {"chunk": 0, "seed": 0})
    logger = run_log.RunLogger(old, 300, 1, start_chunk=1, progress=False, tensorboard=False)
    logger.log_chunk(1, _fake_metrics(), 100, 100, 1.0)
    logger.close()
    for name in ("metrics.csv", "metrics_per_seed.csv"):
        rows = run_log.read_csv(old / name)
        assert [r["chunk"] for r in rows] == [0, 1], name
        assert np.isnan(rows[0]["path_length"]) and rows[1]["path_length"] == 6.0, name


def test_the_progress_bar_starts_after_the_first_chunk(tmp_path, capsys):
    logger = run_log.RunLogger(tmp_path, 300, 1, progress=True, tensorboard=False)
    assert capsys.readouterr().err == ""             # no bar at 0 % while the chunk compiles
    logger.log_chunk(0, _fake_metrics(), 100, 100, 30.0)
    err = capsys.readouterr().err
    assert "100/300" in err and "0/300" not in err.replace("100/300", "")
    logger.close()


def test_a_lost_peer_is_not_called_a_bad_checkpoint(tmp_path, monkeypatch, smoke_run_dir):
    """A collective failing in orbax because another process died (multi-process resume) must
    reach the supervisor as a lost peer, not as "unreadable metadata: delete that folder" about
    a good checkpoint; in a single-process run the same text is still the checkpoint's fault."""
    from train import distributed
    gloo = ValueError("UNKNOWN: Gloo AllGather failed: [pair.cc:547] Connection closed by peer")

    def fail(*a, **k):
        raise gloo

    ckpt = checkpoint.Checkpoints(smoke_run_dir["dir"], read_only=True)
    monkeypatch.setattr(ckpt._mngr, "restore", fail)
    with pytest.raises(GTRLError, match="unreadable metadata"):      # one process: its fault
        ckpt.read_meta()
    monkeypatch.setattr(distributed.jax, "process_count", lambda: 2)
    assert distributed.is_peer_loss(gloo) and not distributed.is_peer_loss(ValueError("bad json"))
    with pytest.raises(ValueError, match="Gloo"):                     # two: the peer's
        ckpt.read_meta()
    with pytest.raises(ValueError, match="Gloo"):
        ckpt.restore_params()


def test_training_seconds_add_up_the_pieces_of_a_resumed_run():
    # wall_s counts from each piece's process start: 10, 20 | resumed: 5, 15 | rebuilt row: NaN
    rows = [{"wall_s": w} for w in (10.0, 20.0, 5.0, 15.0, math.nan)]
    assert run_log.training_seconds(rows) == 35.0
    assert run_log.training_seconds([{"wall_s": 7.5}]) == 7.5
    assert run_log.training_seconds([]) == 0.0
