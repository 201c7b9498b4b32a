"""Multi-process training for real: `gtrl train --distributed` in 2 local CPU processes on
127.0.0.1 (gloo collectives, one CPU device each), started and cleaned up here.

One scenario, step by step (each step needs the one before): a fresh 2-process run of the
session's smoke config stops after its first chunk; a copy of that folder resumes in this
process (one device); the 2-process resume loses process 1 (SIGKILL) and process 0 must stop
with one clear line in bounded time; the folder then resumes in 2 processes to the end. Every
finished run must give, per seed, the metrics of the session's single-process run (conftest
SMOKE: the same seeds). The compile cache of the session (conftest) serves the later
launches, so only the first one compiles.
"""
import contextlib
import csv
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from conftest import SMOKE
from train import checkpoint
from train.run import train

ROOT = pathlib.Path(__file__).parents[1]
TIMING = {"steps_per_s", "updates_per_s", "wall_s"}
FLAGS = ["--preset", "smoke", "--seeds", str(SMOKE.seeds), "--no-progress"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def processes(n: int, out, *extra):
    """n `gtrl train --distributed` processes on a fresh loopback port; killed on exit."""
    port = free_port()
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-m", "cli", "train", "--out", str(out), *FLAGS,
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                               "--process-id", str(i), "--heartbeat-timeout", "10", *extra],
                              env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True)
             for i in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)    # the supervisor and its child
            p.communicate()


def finish(procs, timeout=600):   # (a safety net against a hang)
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], outs


def per_seed(run):
    with open(run / "metrics_per_seed.csv", newline="") as f:
        return [{k: float(v) for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def same(rows, reference):
    """Per (chunk, seed) the same metrics, to float32 tolerance: the sharded programs fuse
    differently from the single-device one."""
    assert len(rows) == len(reference)
    for a, b in zip(rows, reference):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-4, nan_ok=True), (k, a, b)


@pytest.mark.slow
def test_two_processes_train_resume_survive_a_dead_process(smoke_run_dir, tmp_path):
    reference = per_seed(smoke_run_dir["dir"])
    run = tmp_path / "mp"

    # 1. a fresh 2-process run, stopped after its first chunk (a checkpoint)
    with processes(2, run, "--stop-after", "1") as procs:
        codes, outs = finish(procs)
    assert codes == [0, 0], outs
    same(per_seed(run), reference[:SMOKE.seeds])
    # each process wrote its own shards, process 0 the logs (once: one header, one row)
    step = run / "checkpoints" / "0"
    for item in ("state", "params"):
        assert sorted(p.name for p in (step / item).glob("ocdbt.process_*")) == \
               ["ocdbt.process_0", "ocdbt.process_1"]
    assert (step / checkpoint.CHECKSUMS).is_file()
    assert len((run / "metrics.csv").read_text().splitlines()) == 2
    assert len(list((run / "tb").iterdir())) == 1
    assert sorted(p.name for p in run.glob(".gtrl.lock*")) == [".gtrl.lock", ".gtrl.lock.1"]
    assert "env steps/agent" in outs[0][0] and "env steps" not in outs[1][0]   # process 0 reports

    # 2. the 2-process checkpoint resumes in one process (one device) to the same metrics
    single = tmp_path / "single"
    shutil.copytree(run, single)
    train(SMOKE, single, resume=True, preset="smoke")
    same(per_seed(single), reference)

    # 3. process 1 dies: process 0 stops with one clear line, in bounded time
    lock = run / ".gtrl.lock.1"
    lock.unlink()                 # (left by step 1's process 1: it names a finished process)
    with processes(2, run, "--resume") as procs:
        deadline = time.monotonic() + 120
        child = None
        while child is None and time.monotonic() < deadline:   # the training child's pid
            text = lock.read_text() if lock.is_file() else ""
            if text.startswith("process "):
                child = int(text.split()[1])
            time.sleep(0.2)
        assert child is not None, "process 1 never took its lock"
        killed = time.monotonic()
        os.kill(child, signal.SIGKILL)
        procs[0].wait(timeout=60)
        waited = time.monotonic() - killed
        err = procs[0].communicate()[1]
    assert procs[0].returncode == 1 and waited < 60, err
    assert "error: process 1 of the multi-process run stopped" in err, err
    assert "--resume" in err and "Check failure" not in err and "Traceback" not in err, err

    # 4. the folder resumes in 2 processes to the end: the single-process run's metrics
    with processes(2, run, "--resume") as procs:
        codes, outs = finish(procs)
    assert codes == [0, 0], outs
    same(per_seed(run), reference)
    assert checkpoint.Checkpoints(run, read_only=True).steps() == [0, 1]


# The report JAX's runtime printed on this machine when process 1 of 2 was killed (abridged).
ABORT = """E1221 13:25:25.134984   17075 coordination_service.cc:1549] [1210] Use error polling to propagate the following error to all tasks: UNAVAILABLE: The following tasks are unhealthy (stopped sending heartbeats):
1
The tasks have crashed. Check the task logs for an earlier error.
F1221 13:25:25.142322   17086 client.h:80] Terminating process because the JAX distributed service detected fatal errors. This most likely indicates that another task died
*** Check failure stack trace: ***
"""


def test_flags_and_abort_report():
    from gtrl_common.errors import GTRLError
    from train import distributed
    with pytest.raises(GTRLError, match="go together"):
        distributed.initialize("127.0.0.1:1234", None, None)
    with pytest.raises(GTRLError, match="HOST:PORT"):
        distributed.initialize("127.0.0.1", 2, 0)
    with pytest.raises(GTRLError, match="--process-id must be in 0..1"):
        distributed.initialize("127.0.0.1:1234", 2, 2)
    assert distributed.parse_coordinator("node-7:0999") == "node-7:999"
    assert distributed._abort_reason(ABORT, -6).startswith("process 1 of the multi-process run")
    assert "coordinator" in distributed._abort_reason(ABORT.split("\n", 3)[3], -6)
    assert distributed._abort_reason("", -9) == "the training process ended by signal 9"
    lost = "gtrl-distributed: lost a peer: Gloo AllGather failed: Connection closed by peer\n"
    assert "(Gloo AllGather failed" in distributed._abort_reason(lost, 3)
    assert distributed._abort_reason(lost + ABORT, 3).startswith("process 1 of")
