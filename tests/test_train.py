"""End-to-end training on CPU with the `smoke` preset: run folder, seeds, resume, no retrace,
time-out bootstrapping, NaN stop, checkpoints, --init, and the sharded path on 2 fake devices.

Every run here uses the same compiled program (train.loop.get_program caches it per config),
so the suite compiles the smoke chunk once in this process (plus once in the sharded
subprocess).
"""
import csv
import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gtrl_common.errors import GTRLError
from train import checkpoint, loop, policies
from train import train_config as tc
from train import run_log
from train.run import train

from conftest import SMOKE  # the session run's config

pytestmark = pytest.mark.slow   # end-to-end: `pytest -m "not slow"` skips it
TIMING = {"steps_per_s", "updates_per_s", "wall_s"}

# Runs on 2 fake CPU devices (in a subprocess, concurrently with the in-process tests): a
# 1-seed run with seed 1, which make_mesh shards over the env axis (its 2 envs and their replay
# streams on the 2 devices; replay sampling then crosses devices), and the seed-sharded
# layout of a 2-seed state (one agent per device).
SHARDED = r"""
import json, pathlib, sys
import jax
assert len(jax.devices()) == 2, jax.devices()
from train import loop
from train import train_config as tc
from train.run import train
out = pathlib.Path(sys.argv[1])
cfg = tc.build(tc.preset("smoke"), {"seeds": 2, "progress": False})
single = tc.build(cfg, {"seeds": 1, "seed": 1})
env_mesh = loop.make_mesh(1, single.num_envs)
assert dict(env_mesh.shape) == {"seed": 1, "env": 2}
train(single, out / "seed1", preset="smoke")
b = loop.get_program(single, env_mesh).init()
seed_mesh = loop.make_mesh(cfg.seeds, cfg.num_envs)
assert dict(seed_mesh.shape) == {"seed": 2, "env": 1}
a = loop.get_program(cfg, seed_mesh).init()
print(json.dumps({
    "seed1": list(b.replay.frames.sharding.spec),
    "seed1_frames_per_device": sorted({tuple(s.data.shape) for s in b.replay.frames.addressable_shards}),
    "two_seeds": list(a.replay.frames.sharding.spec),
    "two_seeds_params_per_device": sorted({s.data.shape[0] for s in
                                           a.agent.params["actor"]["mean"]["kernel"].addressable_shards})}))
"""


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _same_metrics(a, b):
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k not in TIMING} == \
               {k: v for k, v in y.items() if k not in TIMING}


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, smoke_run_dir):
    # The sharded run compiles in a subprocess on the other core while this one compiles.
    sharded_out = tmp_path_factory.mktemp("sharded") / "run"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", SHARDED, str(sharded_out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=pathlib.Path(__file__).parents[1])
    yield {**smoke_run_dir, "sharded": (proc, sharded_out)}
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def test_run_folder_contents(smoke_run):
    out = smoke_run["dir"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["seeds"] == 2 and cfg["env"]["image_width"] == 16 and cfg["_preset"] == "smoke"
    rows = _rows(out / "metrics.csv")
    assert [int(r["chunk"]) for r in rows] == list(range(SMOKE.num_chunks))
    assert [int(r["env_steps"]) for r in rows] == [100, 200]
    for r in rows:
        assert int(r["episodes"]) > 0
        for k in ("critic_loss", "actor_loss", "alpha", "q"):
            assert np.isfinite(float(r[k]))
        rates = float(r["success_rate"]) + float(r["collision_rate"]) + float(r["timeout_rate"])
        assert rates == pytest.approx(1.0)
        # metres driven per episode: each step moves the robot at most v_max * dt
        step_m = SMOKE.env.v_max * SMOKE.env.dt
        assert 0.0 < float(r["path_length"]) <= step_m * float(r["episode_length"]) + 1e-5
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    # keep_checkpoints = 2 of the smoke preset, checkpoint every chunk
    assert checkpoint.Checkpoints(out, read_only=True).steps() == [0, 1]


def test_seeds_differ_and_are_independent(smoke_run, tmp_path):
    per_seed = _rows(smoke_run["dir"] / "metrics_per_seed.csv")
    s0 = [r for r in per_seed if r["seed"] == "0"]
    s1 = [r for r in per_seed if r["seed"] == "1"]
    assert [r["critic_loss"] for r in s0] != [r["critic_loss"] for r in s1]
    # Agent 1 of a run with seed 0 == agent 0 of a run with seed 1: agents do not interact
    # and agent i's key is PRNGKey(seed + i).
    shifted = tc.build(SMOKE, {"seed": 1})
    train(shifted, tmp_path / "shifted", preset="smoke")
    t0 = [r for r in _rows(tmp_path / "shifted" / "metrics_per_seed.csv") if r["seed"] == "0"]
    for a, b in zip(s1, t0):
        for k in ("episodes", "return", "critic_loss", "actor_loss", "alpha", "q"):
            assert float(a[k]) == pytest.approx(float(b[k]), rel=1e-4, abs=1e-4), k


def test_a_sweep_runs_each_combination_as_the_run_of_its_values(smoke_run, tmp_path):
    """--sweep: agent i runs combination i mod n in one program, as a run with those values
    would: agent 0 (the preset's learning rate) = the session run's agent 0, agent 1 (a
    slower actor) = agent 0 of a one-combination sweep with seed 1; one compiled program
    serves both sweeps (their values are arguments)."""
    from gtrl_jax import sac
    assert tc.SWEEPABLE == tuple(f.name for f in dataclasses.fields(sac.Rates))
    lr = SMOKE.sac.actor_lr
    sweep = tc.build(SMOKE, {"sweep": (f"actor_lr={lr:g},{lr / 4:g}",)})
    assert [a["actor_lr"] for a in sweep.agent_rates()] == [lr, lr / 4]
    summary = train(sweep, tmp_path / "sweep", preset="smoke")
    before = loop.TRACES["chunk"]
    train(tc.build(SMOKE, {"seed": 1, "sweep": (f"actor_lr={lr / 4:g}",)}), tmp_path / "one",
          preset="smoke")
    assert loop.TRACES["chunk"] == before                  # the same compiled chunk
    rows = _rows(tmp_path / "sweep" / "metrics_per_seed.csv")
    plain = _rows(smoke_run["dir"] / "metrics_per_seed.csv")
    one = _rows(tmp_path / "one" / "metrics_per_seed.csv")
    keys = ("episodes", "return", "critic_loss", "actor_loss", "alpha", "q")
    pairs = ((rows, "0", plain, "0"), (rows, "1", one, "0"))
    for a_rows, a, b_rows, b in pairs:
        for x, y in zip([r for r in a_rows if r["seed"] == a], [r for r in b_rows if r["seed"] == b]):
            for k in keys:
                assert float(x[k]) == pytest.approx(float(y[k]), rel=1e-4, abs=1e-4), (a, k)
    # the slower actor did take other steps (else this test could not fail)
    a1 = [float(r["actor_loss"]) for r in rows if r["seed"] == "1"]
    p1 = [float(r["actor_loss"]) for r in plain if r["seed"] == "1"]
    assert a1 != pytest.approx(p1, rel=1e-4)
    assert _rows(tmp_path / "sweep" / "sweep.csv") == [
        {"agent": "0", "combination": "0", "actor_lr": str(lr)},
        {"agent": "1", "combination": "1", "actor_lr": str(lr / 4)}]
    assert [g["label"] for g in summary["per_combination"]] == [f"actor_lr={lr:g}",
                                                                f"actor_lr={lr / 4:g}"]
    assert (tmp_path / "sweep" / "learning_curve.png").stat().st_size > 1000
    from eval.evaluate import evaluate_run     # gtrl eval names each agent's combination
    ev = evaluate_run(tmp_path / "sweep", None, None, 1, 1, agents="1",
                      json_path=tmp_path / "ev.json")
    assert ev["results"][0]["sweep"] == {"actor_lr": lr / 4}
    assert f"; actor_lr={lr / 4:g})" in ev["table"]


@pytest.mark.parametrize("sweep, seeds, message", [
    (("actor_lr=1e-3,3e-4",), 3, "must be a multiple"),
    (("lr=1e-3",), 2, "NAME one of"),
    (("gamma=0.9,1.5",), 2, "gamma must be in"),
    (("tau=0.01,x",), 2, "numbers separated by commas"),
    (("tau=0.01", "tau=0.02"), 1, "swept twice"),
    (("tau=0.01,0.01",), 2, "repeated"),
    (("tau=0.01,0.0100000001",), 2, "repeated"),       # the same float32
    ("actor_lr=1e-3", 1, "must be a tuple"),
])
def test_bad_sweeps_are_refused_with_what_to_do(sweep, seeds, message):
    with pytest.raises(GTRLError, match=message):
        tc.build(SMOKE, {"sweep": sweep, "seeds": seeds})


def test_no_retrace_after_first_chunk(smoke_run, tmp_path):
    assert smoke_run["traces"] <= 1           # 0 if an earlier test module compiled it
    before = loop.TRACES["chunk"]
    # A longer run and a resumed run of the same program trace nothing new.
    train(tc.build(SMOKE, {"total_steps": 300}), tmp_path / "longer", preset="smoke")
    assert loop.TRACES["chunk"] == before
    # nor does a hot start of the same shapes (GTRL beside GoT-SAC): its numbers are arguments
    hot = tc.hot_start(SMOKE, {})
    assert hot.sac.actor_delay > 0 and hot.sac.init_alpha != SMOKE.sac.init_alpha
    assert loop.get_program(hot).compiled is loop.get_program(SMOKE).compiled
    train(hot, tmp_path / "hot", preset="smoke")
    assert loop.TRACES["chunk"] == before
    # ... and they reached the program: alpha starts at init_alpha and stays during actor_delay
    first = _rows(tmp_path / "hot" / "metrics.csv")[0]
    assert float(first["alpha"]) == pytest.approx(hot.sac.init_alpha, rel=1e-6)
    assert float(_rows(smoke_run["dir"] / "metrics.csv")[0]["alpha"]) != pytest.approx(
        hot.sac.init_alpha)


def test_sac_marks_give_rates_hot_start_sweepable_and_the_program_key():
    """The VARIES marks on SACConfig's fields are the one list: sac.Rates holds the AGENT
    fields (= SWEEPABLE), sac.HotStart the RUN fields; the program key ignores RUN fields
    always, AGENT fields with a sweep, and keeps every unmarked field."""
    from gtrl_jax import sac, sac_config
    marks = {f.name: f.metadata.get(sac_config.VARIES) for f in dataclasses.fields(tc.SACConfig)}
    agent = tuple(k for k, v in marks.items() if v == sac_config.AGENT)
    run = tuple(k for k, v in marks.items() if v == sac_config.RUN)
    assert agent == ("actor_lr", "critic_lr", "alpha_lr", "gamma", "tau")
    assert run == ("init_alpha", "actor_delay", "bc_weight", "bc_decay")
    assert tuple(f.name for f in dataclasses.fields(sac.Rates)) == agent == tc.SWEEPABLE
    assert tuple(f.name for f in dataclasses.fields(sac.HotStart)) == run
    hot = sac.hot_start(tc.SACConfig(actor_delay=3, bc_decay=7, bc_weight=0.5))
    assert (hot.actor_delay.dtype, hot.bc_decay.dtype, hot.bc_weight.dtype) == \
        (jnp.int32, jnp.int32, jnp.float32) and int(hot.bc_decay) == 7
    swept = tc.build(SMOKE, {"sweep": ("tau=0.01,0.02",)})
    key = loop.program_key
    for name, value in (("init_alpha", 0.5), ("actor_delay", 9), ("bc_weight", 0.3),
                        ("bc_decay", 4)):              # run: never in the key
        assert key(tc.build(SMOKE, {f"sac.{name}": value})) == key(SMOKE), name
    for name in agent:                                  # agent: in it only without a sweep
        changed = {f"sac.{name}": getattr(SMOKE.sac, name) / 2}
        assert key(tc.build(SMOKE, changed)) != key(SMOKE), name
        assert key(tc.build(swept, changed)) == key(swept), name
    for name, value in (("target_every", 2), ("target_entropy", -1.0),
                        ("two_encoder_passes", True)):   # unmarked: always in it
        assert key(tc.build(swept, {f"sac.{name}": value})) != key(swept), name
    with pytest.raises(GTRLError, match=r"sac\.actor_lr must be a finite number > 0"):
        tc.SACConfig(actor_lr=0.0)


def _flat_sac(d: dict) -> dict:
    """A config dict as it was written before TrainConfig.sac: actor_lr etc. at the top."""
    return {**{k: v for k, v in d.items() if k != "sac"}, **d["sac"]}


@pytest.mark.slow                      # a chunk, its resume and an evaluation (~15 s)
def test_a_run_folder_with_flat_sac_fields_loads_evaluates_and_resumes(smoke_run, tmp_path):
    """A run folder from before TrainConfig.sac (config.json and checkpoint metas with flat
    actor_lr etc.) loads, evaluates, and resumes to the numbers of the uninterrupted run."""
    from eval.evaluate import evaluate_run
    from train import run as run_lib
    out = tmp_path / "old"
    train(SMOKE, out, stop_after=1, preset="smoke")
    config = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps(_flat_sac(config)))
    for chunk in checkpoint.finished_checkpoints(out):
        folder = out / "checkpoints" / str(chunk)
        meta = json.loads((folder / "meta" / "metadata").read_text())
        (folder / "meta" / "metadata").write_text(
            json.dumps({**meta, "config": _flat_sac(meta["config"])}))
        checkpoint.write_checksums(folder)     # sealed as that version sealed it
    old = json.loads((out / "config.json").read_text())
    assert "sac" not in old and old["actor_lr"] == SMOKE.sac.actor_lr
    _, cfg, meta = policies.load_agents(out, None)
    assert cfg == SMOKE and "sac" not in meta["config"]
    ev = evaluate_run(out, None, None, 1, 2, agents="0", json_path=tmp_path / "old.json")
    same = evaluate_run(smoke_run["dir"], 0, None, 1, 2, agents="0", json_path=tmp_path / "n.json")
    assert ev["results"][0]["checkpoint_chunk"] == 0
    assert ev["results"][0]["per_seed"] == same["results"][0]["per_seed"]
    resumed = run_lib.resumed_config(out, "smoke", {}, {}, {})   # what --resume reads
    assert resumed == SMOKE
    train(resumed, out, resume=True, preset="smoke")
    _same_metrics(out / "metrics.csv", smoke_run["dir"] / "metrics.csv")
    _same_metrics(out / "metrics_per_seed.csv", smoke_run["dir"] / "metrics_per_seed.csv")


def test_resume_equals_uninterrupted(smoke_run, tmp_path):
    out = tmp_path / "interrupted"
    train(SMOKE, out, stop_after=1, preset="smoke")
    assert len(_rows(out / "metrics.csv")) == 1
    # A row of a chunk after the newest checkpoint (as a kill would leave) is redone on resume.
    with open(out / "metrics.csv", "a") as f:
        f.write("1" + ",9" * 18 + "\n")
    train(SMOKE, out, resume=True, preset="smoke")
    _same_metrics(out / "metrics.csv", smoke_run["dir"] / "metrics.csv")
    _same_metrics(out / "metrics_per_seed.csv", smoke_run["dir"] / "metrics_per_seed.csv")
    prog = loop.get_program(SMOKE)
    a, _ = checkpoint.Checkpoints(out, read_only=True).restore(prog.abstract_state())
    b, _ = checkpoint.Checkpoints(smoke_run["dir"], read_only=True).restore(prog.abstract_state())
    jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)


def test_timeouts_bootstrap_terminals_do_not(smoke_run):
    """In the replay of a finished run: time-outs (step == max_steps) are never terminal,
    goal/collision transitions (|reward| >= 100 - small shaping terms) always are."""
    prog = loop.get_program(SMOKE)
    state, _ = checkpoint.Checkpoints(smoke_run["dir"], read_only=True).restore(prog.abstract_state())
    r = state.replay
    step, term, rew = np.asarray(r.step), np.asarray(r.terminal), np.asarray(r.reward)
    mask = step >= 1                          # slots that end a transition
    timeouts = mask & (step == SMOKE.env.max_steps) & (np.abs(rew) < 50)
    assert timeouts.any() and not term[timeouts].any()
    big = mask & (np.abs(rew) > 50)
    assert big.any() and term[big].all()
    assert not term[mask & (np.abs(rew) < 50)].any()


class _JittedPieces:
    """The env with its heavy pieces (physics, sampler, renderer) jitted once each, so that
    AutoReset, our step and the plain step share three small compilations instead of
    compiling all three whole steps."""

    def __init__(self, env):
        self._env = env
        self.config = env.config
        self.transition = jax.jit(env.transition)
        self.sampler = types.SimpleNamespace(sample=jax.jit(env.sampler.sample))
        self.observe = jax.jit(env.observe)

    def __getattr__(self, name):                 # data_at, pack: cheap, run eagerly
        return getattr(self._env, name)

    @property
    def unwrapped(self):
        return self


def test_autoreset_final_obs_is_true_next_obs():
    from envs.nav_env import NavEnv
    from envs.wrappers import autoreset_step, final_observation
    env = _JittedPieces(loop.get_program(SMOKE).env)
    state = NavEnv.reset(env, jax.random.PRNGKey(3))
    state = state.replace(info={**state.info, "steps": jnp.int32(SMOKE.env.max_steps - 1)})
    action = jnp.array([-1.0, 0.3])          # v = 0: no goal, no collision -> a time-out
    ours, tr, final = autoreset_step(env, state, action)
    assert float(tr.truncation) == 1.0 and float(tr.done) == 1.0
    plain = NavEnv.step(env, state, action)      # no reset: the true next observation
    jax.tree_util.tree_map(np.testing.assert_array_equal, final_observation(env, final),
                           plain.obs)
    assert not np.array_equal(np.asarray(ours.obs["image"]), np.asarray(plain.obs["image"]))


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    prog = loop.get_program(SMOKE)
    real = loop.Program.run_chunk
    calls = {"n": 0}

    def poisoned(self, ts):
        ts, m = real(self, ts)
        calls["n"] += 1
        if calls["n"] == 2:
            m = {**m, "critic_loss": np.array([1.0, np.nan])}
        return ts, m

    monkeypatch.setattr(loop.Program, "run_chunk", poisoned)
    with pytest.raises(run_log.TrainingDiverged, match="critic_loss became nan in chunk 1"):
        train(SMOKE, tmp_path / "nan", program=prog, preset="smoke")
    assert checkpoint.Checkpoints(tmp_path / "nan", read_only=True).steps() == [0]
    assert len(_rows(tmp_path / "nan" / "metrics.csv")) == 1


def test_corrupt_mismatched_and_partial_checkpoints(smoke_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(smoke_run["dir"], run)
    prog = loop.get_program(SMOKE)
    # A half-written save (orbax temp folder) is invisible: the newest finished one loads.
    (run / "checkpoints" / "7.orbax-checkpoint-tmp-123").mkdir()
    ck = checkpoint.Checkpoints(run, read_only=True)
    assert ck.latest() == 1
    # Another config's state layout -> one clear error.
    other = loop.get_program(tc.build(SMOKE, {"buffer_size": 128}))
    with pytest.raises(GTRLError, match="different training state"):
        ck.restore(other.abstract_state())
    # Corrupt array data -> one clear error.
    for f in (run / "checkpoints" / "1" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "ocdbt" not in f.name and f.suffix != ".json":
            f.write_bytes(b"garbage")
    with pytest.raises(GTRLError, match="corrupt|unreadable"):
        checkpoint.Checkpoints(run, read_only=True).restore(prog.abstract_state())
    # Resuming a finished-with-another-config folder through the CLI checks the config too.
    meta = checkpoint.Checkpoints(smoke_run["dir"], read_only=True).read_meta()
    assert checkpoint.config_mismatch(meta["config"], tc.build(SMOKE, {"sac.gamma": 0.9}).to_dict())
    # a checkpoint written before a TrainConfig field existed (sweep, say) resumes: the
    # missing field counts as its default, any real difference still shows
    from train.run import checkpoint_config_diffs
    older = {k: v for k, v in meta["config"].items() if k != "sweep"}
    assert checkpoint_config_diffs(older, SMOKE) == []
    assert checkpoint_config_diffs(older, tc.build(SMOKE, {"sac.gamma": 0.9})) == [
        f"sac.gamma: checkpoint {SMOKE.sac.gamma!r} vs now 0.9"]
    # one written before the sac group (flat actor_lr etc.) too
    flat = {k: v for k, v in meta["config"].items() if k != "sac"}
    assert checkpoint_config_diffs({**flat, **meta["config"]["sac"]}, SMOKE) == []


def test_init_from_pretrained_export(smoke_run, tmp_path):
    from gtrl_jax.export import export_policy
    prog = loop.get_program(SMOKE)
    params, _ = checkpoint.Checkpoints(smoke_run["dir"], read_only=True).restore_params()
    agent1 = jax.tree_util.tree_map(lambda x: np.asarray(x[1]), params)
    path = tmp_path / "pre.npz"
    export_policy(agent1, SMOKE.model, path, SMOKE.env)
    template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
    loaded = policies.load_pretrained(path, SMOKE.model, SMOKE.env, template)
    state = prog.init(loaded)
    for part in ("encoder", "actor"):
        for seed in range(2):
            jax.tree_util.tree_map(lambda a, b: np.testing.assert_array_equal(a[seed], b),
                                   state.agent.params[part], agent1[part])
    # the target encoder (shared layout) starts from the pre-trained encoder too
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_array_equal(a[0], b),
                           state.agent.target_params["encoder"], agent1["encoder"])
    # the critic is still each seed's own random init
    c = state.agent.params["critic"]["q1"]["out"]["kernel"]
    assert not np.array_equal(np.asarray(c[0]), np.asarray(c[1]))
    with pytest.raises(GTRLError, match="another model or camera"):
        policies.load_pretrained(path, tc.build(SMOKE, model={"dim": 16}).model, SMOKE.env,
                                 template)
    with pytest.raises(GTRLError, match="env.image_width"):
        policies.load_pretrained(path, SMOKE.model, tc.build(SMOKE, env={"image_width": 32}).env,
                                 template)
    with pytest.raises(GTRLError, match="does not exist"):
        policies.load_pretrained(tmp_path / "nope.npz", SMOKE.model, SMOKE.env, template)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(GTRLError, match="not a gtrl policy file"):
        policies.load_pretrained(tmp_path / "bad.npz", SMOKE.model, SMOKE.env, template)




def _sharded_result(smoke_run):
    proc, out = smoke_run["sharded"]
    if "result" not in smoke_run:
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr[-3000:]
        smoke_run["result"] = json.loads(stdout.strip().splitlines()[-1])
    return smoke_run["result"], out


def _close(a, b, seeds_a, seeds_b):
    ra = [r for r in _rows(a) if r["seed"] in seeds_a]
    rb = [r for r in _rows(b) if r["seed"] in seeds_b]
    assert len(ra) == len(rb) > 0
    for x, y in zip(ra, rb):
        assert x["episodes"] == y["episodes"]
        # vmap over 1 vs 2 seeds and SPMD partitioning may change float rounding (~1e-7)
        for k in ("return", "critic_loss", "actor_loss", "alpha", "q", "entropy"):
            assert float(x[k]) == pytest.approx(float(y[k]), rel=1e-3, abs=1e-3), k


def test_sharded_over_two_fake_cpu_devices(smoke_run):
    """A 1-seed run with seed 1, env-sharded over the 2 fake devices, reproduces agent 1 of
    the in-process unsharded 2-seed run: sharding changes nothing, and a single-seed run equals
    its agent in a multi-seed run."""
    info, out = _sharded_result(smoke_run)
    assert info["seed1"] == ["seed", "env"]
    # each device holds 1 of the 2 env streams: (seeds, envs, slots, H, W, C)
    assert info["seed1_frames_per_device"] == [[1, 1, 128, 12, 16, 3]]
    # seed-sharded: each device holds one agent's params
    assert info["two_seeds"] == ["seed", "env"] and info["two_seeds_params_per_device"] == [1]
    _close(out / "seed1" / "metrics_per_seed.csv", smoke_run["dir"] / "metrics_per_seed.csv",
           ("0",), ("1",))


def test_make_mesh_rules():
    devs = [jax.devices()[0]] * 1
    assert loop.make_mesh(3, 4, devs) is None
    with pytest.raises(GTRLError, match="must divide num_envs"):
        loop.make_mesh(1, 3, list(range(2)))    # plain ints stand in for devices


def test_evaluation_during_training_logs_keeps_the_best_and_stops_at_the_target(tmp_path):
    from gtrl_jax.runtime import policy_file
    from train import run as run_lib
    prog = loop.get_program(SMOKE)
    cfg = tc.build(SMOKE, {"total_steps": 500, "eval_every": 1, "stop_at_success": 0.7})
    with pytest.raises(GTRLError, match="eval_every needs an evaluator"):
        train(cfg, tmp_path / "none", program=prog, preset="smoke")
    # what the fixed set would say, per chunk and agent (the real one: test_cli_eval_every)
    scripted = [[0.2, 0.4], [0.1, 0.3], [0.9, 0.6], [1.0, 1.0], [1.0, 1.0]]
    seen = []

    def evaluator(params):
        assert np.asarray(params["actor"]["mean"]["kernel"]).shape[0] == 2    # both agents
        seen.append(params)
        return [{"success": s, "return": 10 * s} for s in scripted[len(seen) - 1]]

    out = tmp_path / "r"
    summary = train(cfg, out, program=prog, preset="smoke", evaluator=evaluator)
    assert summary["reached_target"] == 0.7 and summary["chunk"] == 2 and len(seen) == 3
    rows = _rows(out / "metrics.csv")
    assert [float(r["eval_success"]) for r in rows] == pytest.approx([0.3, 0.2, 0.75])
    assert [float(r["eval_success_std"]) for r in rows] == pytest.approx([0.1, 0.1, 0.15])
    assert [float(r["eval_success"]) for r in _rows(out / "metrics_per_seed.csv")] == \
        pytest.approx([0.2, 0.4, 0.1, 0.3, 0.9, 0.6])
    assert checkpoint.Checkpoints(out, read_only=True).latest() == 2   # saved when it stopped
    best = json.loads((out / "best" / "best.json").read_text())
    assert (best["chunk"], best["agent"], best["success"]) == (2, 0, 0.9)
    _, arrays = policy_file.read(out / "best" / "policy.npz")
    params, _ = checkpoint.Checkpoints(out, read_only=True).restore_params(2)
    np.testing.assert_array_equal(arrays["actor/mean/kernel"],
                                  np.asarray(params["actor"]["mean"]["kernel"])[0])
    tb = b"".join(p.read_bytes() for p in (out / "tb").iterdir())
    assert b"eval/success" in tb and b"seed_1/eval_success" in tb
    # a worse evaluation leaves the kept policy alone
    assert run_lib.keep_best(out, cfg, 3, seen[0], [{"success": 0.5, "return": 0.0}] * 2) is None
    assert json.loads((out / "best" / "best.json").read_text()) == best


def test_cli_eval_every_uses_the_fixed_evaluation_set(tmp_path, capsys):
    from cli.main import main as cli_main
    from eval import protocol
    from gtrl_jax.compile_options import fast_compile_options
    from gtrl_jax.runtime import policy_file
    out = tmp_path / "r"
    assert cli_main(["train", "--preset", "smoke", "--seeds", "2", "--no-progress", "--out",
                     str(out), "--eval-every", "2", "--eval-seeds", "1", "--eval-episodes",
                     "3"]) == 0
    assert "best policy:" in capsys.readouterr().out
    rows = _rows(out / "metrics.csv")
    assert rows[0]["eval_success"] in ("", "nan") and rows[1]["eval_success"] not in ("", "nan")
    # the same numbers from the protocol itself, on the checkpoint's agents
    params, cfg, _ = policies.load_agents(out, 1)
    env = loop.get_program(cfg).env
    nets = loop.get_program(cfg).nets
    success = [protocol.evaluate(env, nets, jax.tree_util.tree_map(lambda x: x[a], params),
                                 cfg.world, cfg.env.max_steps, cfg.env.dt, 1, 3,
                                 fast_compile_options(True))["summary"]["success"]["mean"]
               for a in range(2)]
    assert float(rows[1]["eval_success"]) == pytest.approx(np.mean(success))
    best = json.loads((out / "best" / "best.json").read_text())
    assert best["chunk"] == 1 and best["success"] == max(success)
    meta, _ = policy_file.read(out / "best" / "policy.npz")
    assert "chunk 1" in meta["source"]
