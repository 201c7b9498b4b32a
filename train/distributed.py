"""Multi-process training through JAX's multi-controller runtime (`gtrl train --distributed`).

Every process (one per host, or one per device) runs the same command. `initialize` connects
them: explicitly (`--coordinator HOST:PORT --num-processes N --process-id I`) or from the
cluster's own variables (SLURM's SLURM_NTASKS / SLURM_PROCID / SLURM_STEP_NODELIST, Open MPI's,
TPU pods': what `jax.distributed.initialize()` detects). CPU processes talk through gloo
collectives, so several processes on one machine (127.0.0.1) run the real multi-process path.
The Program's ("seed", "env") mesh then spans the devices of all processes (train/loop.py).

What each process writes: process 0 alone writes config.json, metrics, TensorBoard events and
the learning curve; every process writes its own shards of a checkpoint (orbax's multi-process
saving: RUN/checkpoints/<chunk>/<item>/ocdbt.process_<i>/), and process 0 the metadata and
checksums once all shards are in. Each process holds its own lock file in the run folder, so a
second job on the same folder is refused by every process of it. Decisions that end a run
between chunks (a signal, a time budget) are agreed by all processes (`agree_any`), so they
all save the same checkpoint and stop together.

A process that dies: JAX's coordination service notices at once when its connection drops
(a lost host: after `heartbeat_timeout` seconds without a heartbeat; a live but stuck
process keeps sending them and is not detected) and aborts every other process
from a C++ thread. So that this ends in one clear line instead of a C++ stack trace,
`--distributed` runs the training in a child process (`supervise`) that passes its output
through and turns such an abort (or a collective that failed first: `lost_peer`) into one
`error:` line naming the process that stopped; a process that fails on its own (a GTRLError,
an I/O error) prints its error and exits at once (`exit_now`), which the others see as a dead
task. The run folder keeps its newest finished
checkpoint: the same command with `--resume` continues.
"""
from __future__ import annotations

import codecs
import os
import re
import signal
import subprocess
import sys
import threading
import time
import traceback

import jax
from jax.experimental import multihost_utils
import numpy as np

from gtrl_common.errors import GTRLError

CHILD_ENV = "GTRL_DISTRIBUTED_CHILD"    # set in the supervised training process
_FATAL = "JAX distributed service detected fatal errors"
_LOST = "gtrl-distributed: lost a peer:"     # the child's note to its supervisor
# how a collective or the coordination service fails when another process is gone
_PEER_LOSS = re.compile(r"Gloo|Connection (closed|reset)|Broken pipe|coordination|"
                        r"DEADLINE_EXCEEDED|UNAVAILABLE|NCCL", re.IGNORECASE)


def process_index() -> int:
    return jax.process_index()


def process_count() -> int:
    return jax.process_count()


def is_lead() -> bool:
    """Process 0: the one that writes the run folder's logs."""
    return process_index() == 0


def lock_name() -> str:
    """Run-folder lock file of this process: each process of a job holds its own."""
    i = process_index()
    return ".gtrl.lock" if i == 0 else f".gtrl.lock.{i}"


def parse_coordinator(text: str) -> str:
    """HOST:PORT, checked (GTRLError otherwise)."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise GTRLError(f"--coordinator {text!r}: expected HOST:PORT (e.g. 10.0.0.1:1234, the "
                        f"address of process 0 and a free port on it)")
    return f"{host}:{int(port)}"


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, heartbeat_timeout: int = 100,
               init_timeout: int = 300) -> None:
    """Connect this process to the others (before anything touches a jax device); all three
    of coordinator / num_processes / process_id, or none of them (the cluster's variables)."""
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise GTRLError("--coordinator, --num-processes and --process-id go together: pass all "
                        "three, or none to read them from the cluster (SLURM, Open MPI, TPU)")
    if all(given):
        coordinator = parse_coordinator(coordinator)
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise GTRLError(f"--process-id must be in 0..{num_processes - 1} and --num-processes "
                            f">= 1; got {process_id} of {num_processes}")
    # CPU devices of different processes reduce through gloo (a no-op setting on GPU/TPU).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id,
                                   initialization_timeout=init_timeout,
                                   heartbeat_timeout_seconds=heartbeat_timeout)
    except ValueError as e:       # no cluster environment found
        raise GTRLError(f"--distributed: no cluster environment found ({str(e).rstrip('.')}); "
                        f"pass --coordinator HOST:PORT --num-processes N --process-id I") from None
    except RuntimeError as e:
        raise GTRLError(f"--distributed: cannot join the other processes "
                        f"({str(e).splitlines()[0][:300]})") from None
    # Nobody writes the run folder before every process has read it (`gtrl train` decides
    # "new run or resume" before it connects).
    multihost_utils.sync_global_devices("gtrl-start")


def agree_any(flag: bool) -> bool:
    """True on every process if it is True on any (one small collective; free alone)."""
    if jax.process_count() == 1:
        return bool(flag)
    return bool(np.any(multihost_utils.process_allgather(np.asarray([bool(flag)]))))


def watch_parent() -> None:
    """In the supervised child: end at once if the supervisor goes (killed with SIGKILL, it
    cannot stop its child), so that no orphan keeps training or holds the others up."""
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        print("gtrl train: error: the supervising process is gone; stopping", file=sys.stderr)
        exit_now(1)

    threading.Thread(target=watch, daemon=True, name="gtrl-watch-parent").start()


def is_peer_loss(error: BaseException) -> bool:
    """Whether an exception is a collective or the coordination service failing because
    another process of a multi-process run is gone (never in a single-process run)."""
    return jax.process_count() > 1 and bool(_PEER_LOSS.search(f"{type(error).__name__} {error}"))


def lost_peer(error: BaseException) -> None:
    """End this process after an unexpected exception: a collective that failed because
    another process is gone is reported once, by the supervisor (after a pause in which the
    runtime's own abort, which names that process, usually arrives); anything else is a bug
    and keeps its traceback."""
    text = (str(error).strip().splitlines() or [type(error).__name__])[0][:300]
    if not is_peer_loss(error):
        traceback.print_exc()
        exit_now(1)
    print(f"{_LOST} {text}", file=sys.stderr, flush=True)
    time.sleep(10)
    exit_now(3)


def exit_now(code: int) -> None:
    """End a failed process of a multi-process run at once: a normal exit would wait at
    jax's shutdown barrier for processes that wait for this one in a collective."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def supervise(argv: list[str]) -> int:
    """Run `python -m cli *argv` as a child (CHILD_ENV set), passing its output through; an
    abort by JAX's distributed runtime (another process died) becomes one error line."""
    env = {**os.environ, CHILD_ENV: "1"}
    child = subprocess.Popen([sys.executable, "-m", "cli", *argv], env=env,
                             stderr=subprocess.PIPE)
    held: list[str] = []          # the runtime's fatal report, kept off the terminal

    def relay():
        decode = codecs.getincrementaldecoder("utf-8")(errors="replace").decode
        pending = ""
        while data := os.read(child.stderr.fileno(), 65536):
            # \r ends a line too (splitlines): a progress bar's redraw passes at once
            lines = (pending + decode(data)).splitlines(keepends=True)
            pending = lines.pop() if lines and not lines[-1].endswith(("\n", "\r")) else ""
            for line in lines:
                if held or _FATAL in line or line.startswith(_LOST) \
                        or re.match(r"[EF]\d{4} .*coordination", line):
                    held.append(line)
                else:
                    sys.stderr.write(line)
            sys.stderr.flush()
        (held.append if held else sys.stderr.write)(pending)

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()

    def forward(signum, frame):   # SLURM/kill signal the supervisor; Ctrl-C reaches both
        if signum != signal.SIGINT:
            child.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = child.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    thread.join(timeout=5)
    report = "".join(held)
    if code >= 0 and _FATAL not in report and _LOST not in report:
        sys.stderr.write(report)
        return code
    print(f"gtrl train: error: {_abort_reason(report, code)}; this process stopped too. The run "
          f"folder keeps its newest finished checkpoint: run the same command with --resume "
          f"on every process to continue", file=sys.stderr)
    return 1


def _abort_reason(report: str, code: int) -> str:
    m = re.search(r"unhealthy \(stopped sending heartbeats\):\s*([\d\s,]+)", report)
    if m:
        ids = ", ".join(re.findall(r"\d+", m.group(1)))
        return f"process {ids} of the multi-process run stopped (died or lost its connection)"
    if _FATAL in report:
        return "another process of the multi-process run stopped, or the coordinator (process " \
               "0) is gone"
    m = re.search(re.escape(_LOST) + r" (.*)", report)
    if m:
        return f"another process of the multi-process run stopped or cannot be reached " \
               f"({m.group(1).strip()})"
    return f"the training process ended by signal {-code}"
