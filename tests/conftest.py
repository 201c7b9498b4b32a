"""Shared fixtures: one smoke training run for every test module that needs a run folder.

Training the smoke preset (2 seeds, 2 chunks) compiles the chunk program once per process
(train.loop.get_program caches it), and the run itself takes a few seconds; the modules that
read a run folder (test_train, test_eval, test_export) share this one. Treat it as read-only:
copy it (shutil.copytree) before changing it.

Markers: `slow` marks the end-to-end tests (whole training runs, CLI pipelines, subprocesses),
so that `pytest -m "not slow"` is the quick inner loop; CI and `make test` run everything.
"""
import os
import tempfile

# XLA's backend optimisation level 0 for every program the tests compile, the CLI's included
# (the subprocesses inherit it): compiles take about half as long, and the suite compiles far
# more than it runs (the smoke preset's programs are compiled at level 0 anyway).
# Where this XLA has it, also the CPU's older loop emitters (gtrl_jax/compile_options.py:
# half the compile time again). An unknown flag in XLA_FLAGS aborts the process, so a child
# process tries it first; the answer is passed on to the workers and subprocesses.
_FAST = " --xla_backend_optimization_level=0"
if "GTRL_TEST_XLA_FLAGS" not in os.environ:
    import subprocess
    import sys
    from gtrl_jax.compile_options import CPU_QUICK   # (imports no jax: the flags still count)
    _try = os.environ.get("XLA_FLAGS", "") + _FAST + "".join(
        f" --{name}={str(value).lower()}" for name, value in CPU_QUICK.items())
    _ok = subprocess.run([sys.executable, "-c", "import jax.numpy as n; n.zeros(1).block_until_ready()"],
                         env={**os.environ, "XLA_FLAGS": _try, "JAX_PLATFORMS": "cpu"},
                         capture_output=True, timeout=120).returncode == 0
    os.environ["GTRL_TEST_XLA_FLAGS"] = (_try if _ok else os.environ.get("XLA_FLAGS", "") + _FAST).strip()
os.environ["XLA_FLAGS"] = os.environ["GTRL_TEST_XLA_FLAGS"]

import pytest  # noqa: E402

from train import loop  # noqa: E402
from train import train_config as tc  # noqa: E402
from train.run import train  # noqa: E402

# One compilation cache for the session and its subprocesses (train.compile_cache): the same
# program compiled in a subprocess (sharded run, SIGTERM, README blocks) loads from it.
os.environ.setdefault("GTRL_COMPILE_CACHE", tempfile.mkdtemp(prefix="gtrl-xla-cache-"))
from train import compile_cache  # noqa: E402

compile_cache.enable()

# The longest files start first (make test keeps this order: --no-loadscope-reorder), so that
# with pytest-xdist they do not end alone.
LONG_FIRST = ("test_study.py", "test_distributed.py", "test_planner.py", "test_train.py",
              "test_run_folders.py",
              "test_readme.py", "test_loop_navigation.py", "test_export.py", "test_pretrain.py",
              # the longest files of the quick tier (-m "not slow"), so that no worker idles
              "test_networks.py", "test_env.py", "test_encoders.py", "test_losses.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: keeps the rest


SMOKE = tc.build(tc.preset("smoke"), {"seeds": 2, "progress": False})


@pytest.fixture(scope="session")
def smoke_run_dir(tmp_path_factory):
    """{"dir", "summary", "traces"} of one finished smoke run (SMOKE: 2 seeds, 2 chunks)."""
    out = tmp_path_factory.mktemp("smoke") / "run"
    traces = loop.TRACES["chunk"]
    summary = train(SMOKE, out, preset="smoke")
    return {"dir": out, "summary": summary, "traces": loop.TRACES["chunk"] - traces}
