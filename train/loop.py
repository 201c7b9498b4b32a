"""The training run as one compiled program per chunk: env steps, replay inserts, SAC updates.

One *iteration* of one agent: act in its `num_envs` envs (a stochastic policy sample, or uniform
random actions during the first `random_steps`), step them (an ended episode restarts at a new
start and goal, as envs.wrappers.AutoReset), insert the transitions into the frame-sharing
replay, then run `updates_per_step` SAC gradient steps once the replay holds `learning_starts`
transitions. Time-outs store their true final observation (rendered only in iterations where
some env timed out) so that their TD target bootstraps; goal/collision transitions are terminal.
A *chunk* is `lax.scan` over `chunk_steps / num_envs` iterations with the metric reductions
inside the program; the seed `vmap` sits inside the scan, so the two `lax.cond`s of an
iteration (final frames, updates) really skip work. `seeds = 5` trains 5 independent agents (own
keys, params, envs and buffers) in one program. Python only logs and checkpoints between chunks;
`get_program` compiles each configuration once per process and `TRACES` counts traces; the
hot-start numbers (random_steps and the SAC fields marked RUN: `Program.schedule`)
are arguments of the compiled programs, so a hot-started run (GTRL) and one from scratch
(GoT-SAC) of the same shapes share them.

Several devices: a Mesh ("seed", "env") shards the seed axis over as many devices as divide
`seeds` and the env axis (envs and their replay streams) over the rest; an agent's params live
on its seed shard (replicated over its env shards, so env sharding parallelises env steps,
not SAC updates). XLA's SPMD partitioner turns replay sampling into local gathers plus a small
all-reduce of the sampled batch (no all-gather of the frames). Several processes (hosts):
train/distributed.py connects them before the Program is built (`gtrl train --distributed`);
the mesh then spans `jax.devices()` of all processes, the state is created directly on its
shards (jit with out_shardings), orbax saves each process's shards, metrics are all-gathered
and only process 0 writes logs. tests/test_distributed.py runs it with 2 CPU processes on
one machine (gloo collectives); several hosts and GPUs have not been run.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from envs import make_env
from envs.wrappers import batched_autoreset_step, final_observation
from gtrl_jax import replay as rb
from gtrl_jax import sac
from gtrl_jax import sac_config
from gtrl_jax.compile_options import fast_compile_options
from gtrl_common.errors import check
from gtrl_jax.networks import make_networks

TRACES = {"chunk": 0}   # incremented each time the chunk program is traced (tests: no retrace)


@struct.dataclass
class EpisodeStats:
    """Running sums of the episodes in progress, one entry per env."""
    ret: jax.Array        # float32 (E,) return so far
    length: jax.Array     # int32 (E,) steps so far
    path: jax.Array       # float32 (E,) distance driven so far (m)


@struct.dataclass
class TrainState:
    """Everything one agent's run needs to continue bit-for-bit (vmapped: leading seed axis)."""
    agent: sac.SACState
    env_state: Any
    replay: rb.ReplayState
    stats: EpisodeStats
    key: jax.Array
    env_steps: jax.Array  # int32, env steps of this agent (all its envs)


@dataclasses.dataclass(frozen=True, eq=False)
class Program:
    """The compiled pieces of one training configuration (env, networks, hyper-parameters)."""
    cfg: Any                 # train.train_config.TrainConfig
    env: Any
    nets: Any
    mesh: Mesh | None = None
    compiled: dict = dataclasses.field(default_factory=dict)   # jitted fns, shared by replace()

    # ---- sizes -------------------------------------------------------------------------
    @property
    def iterations(self) -> int:
        return self.cfg.chunk_steps // self.cfg.num_envs

    @property
    def jit_options(self) -> dict:
        return fast_compile_options(self.cfg.fast_compile)

    def schedule(self) -> dict:
        """The hot-start numbers of this config as arrays: arguments of the init and chunk
        programs (program_key leaves them out), not constants compiled into them; with a
        sweep also every agent's learning rates, γ and τ (`rates`, sac.Rates of (seeds,))."""
        c = self.cfg
        sched = {"random_steps": np.int32(c.random_steps),
                 "hot": jax.tree_util.tree_map(np.asarray, sac.hot_start(c.sac))}
        if c.sweep:   # per-agent rates (seeds,): vmapped like the agents
            per_agent = c.agent_rates()
            sched["rates"] = sac.Rates(**{k: np.asarray([a[k] for a in per_agent], np.float32)
                                          for k in per_agent[0]})
        return sched

    # ---- one agent ---------------------------------------------------------------------
    def _reset_one(self, key):
        """The fresh env states of one seed. `init` runs it as a program of its own: it does
        not depend on the model, so runs that share an env (the study's methods, the ablation)
        share its compiled program through the persistent compilation cache."""
        k_env = jax.random.split(key, 3)[1]
        return jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))

    def _init_one(self, key, init_params=None, use_init=False, env_state=None,
                  init_alpha=None) -> TrainState:
        c, m, e = self.cfg, self.cfg.model, self.cfg.env
        k_params, _, k_run = jax.random.split(key, 3)        # the middle key: _reset_one's
        params = self.nets.init(k_params)
        if init_params is not None:          # pre-trained encoder/actor, the same for every seed
            params = {**params, **jax.tree_util.tree_map(
                lambda pre, own: jnp.where(use_init, pre, own), init_params,
                {k: params[k] for k in init_params})}
        env_state = self._reset_one(key) if env_state is None else env_state
        replay = rb.init(c.buffer_size, c.num_envs, e.frame_shape, m.goal_dim, m.action_dim,
                         stack=e.frames)
        zeros = jnp.zeros((c.num_envs,), jnp.float32)
        return TrainState(agent=sac.init_state(params, c.sac, m.critic_layout, init_alpha),
                          env_state=env_state,
                          replay=replay,
                          stats=EpisodeStats(ret=zeros, length=jnp.zeros((c.num_envs,), jnp.int32),
                                             path=zeros),
                          key=k_run, env_steps=jnp.zeros((), jnp.int32))

    def _act_and_step(self, ts: TrainState, random_steps):
        """Policy (or random) actions, env step with auto-reset. Per seed."""
        key, k_act, k_rand, k_upd = jax.random.split(ts.key, 4)
        obs = ts.env_state.obs
        policy_action, _ = self.nets.sample_action(ts.agent.params, obs, k_act)
        random_action = jax.random.uniform(k_rand, policy_action.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(ts.env_steps < random_steps, random_action, policy_action)
        env_state, tr, final = batched_autoreset_step(self.env, ts.env_state, action)
        return key, k_upd, action, env_state, tr, final

    def _store(self, ts: TrainState, key, action, env_state, tr, next_obs):
        """Replay insert and episode bookkeeping. Per seed."""
        c = self.cfg
        obs = ts.env_state.obs
        done = tr.done > 0
        success = tr.success > 0
        collision = tr.collision > 0
        terminal = success | collision            # time-outs are truncations: they bootstrap
        replay = rb.insert(ts.replay, obs, action, tr.reward, next_obs, terminal, done)
        moved = jnp.linalg.norm(tr.pose[:, :2] - ts.env_state.info["pose"][:, :2], axis=-1)
        ret = ts.stats.ret + tr.reward
        length = ts.stats.length + 1
        path = ts.stats.path + moved
        ep = {"episodes": jnp.sum(done), "return_sum": jnp.sum(jnp.where(done, ret, 0.0)),
              "success": jnp.sum(done & success), "collision": jnp.sum(done & collision),
              "timeout": jnp.sum(done & ~terminal),
              "length_sum": jnp.sum(jnp.where(done, length, 0)),
              "path_sum": jnp.sum(jnp.where(done, path, 0.0))}
        stats = EpisodeStats(ret=jnp.where(done, 0.0, ret), length=jnp.where(done, 0, length),
                             path=jnp.where(done, 0.0, path))
        return ts.replace(env_state=env_state, replay=replay, stats=stats, key=key,
                          env_steps=ts.env_steps + c.num_envs), ep

    def sac_updates(self, agent, replay, key, allowed, hot=None, rates=None):
        """`updates_per_step` SAC steps; a seed whose replay is not ready keeps its agent.
        `hot`: the schedule's sac.HotStart (default: this config's, as constants); `rates`:
        this agent's sac.Rates (a sweep's), None for the config's as constants."""
        c = self.cfg
        hot = sac.hot_start(c.sac) if hot is None else hot

        def one(agent, k):
            k_sample, k_sac = jax.random.split(k)
            batch = rb.sample(replay, k_sample, c.batch_size)
            return sac.update(agent, batch, k_sac, self.nets, c.sac, c.model.critic_layout, hot,
                              rates)

        new, metrics = jax.lax.scan(one, agent, jax.random.split(key, c.updates_per_step))
        agent = jax.tree_util.tree_map(lambda n, o: jnp.where(allowed, n, o), new, agent)
        return agent, jax.tree_util.tree_map(jnp.mean, metrics)

    def _iteration(self, ts: TrainState, sched: dict):
        """One iteration of all seeds. The seed vmap sits inside, so the two lax.conds below
        are real branches (skipped work), not vmapped selects."""
        c = self.cfg
        key, k_upd, action, env_state, tr, final = jax.vmap(
            self._act_and_step, in_axes=(0, None))(ts, sched["random_steps"])
        truncated = (tr.truncation > 0) & (tr.done > 0)
        # The true final frame costs a second render; only time-outs need it.
        final_obs = jax.lax.cond(
            jnp.any(truncated),
            lambda f: jax.vmap(jax.vmap(lambda x: final_observation(self.env, x)))(f),
            lambda f: jax.tree_util.tree_map(jnp.zeros_like, env_state.obs), final)
        # Non-done: the stepped obs is s_{t+1}. Terminal: s_T is masked out of the TD target,
        # any frame will do (the new episode's first). Time-out: the true s_T.
        pick = lambda a, b: jnp.where(truncated.reshape(truncated.shape + (1,) * (a.ndim - 2)), a, b)
        next_obs = jax.tree_util.tree_map(pick, final_obs, env_state.obs)
        ts, ep = jax.vmap(self._store)(ts, key, action, env_state, tr, next_obs)

        ready = jax.vmap(rb.size)(ts.replay) >= max(c.learning_starts, 1)
        ready = ready & (c.updates_per_step > 0)
        if c.updates_per_step == 0:
            return ts, {**ep, "updated": ready}
        # (the metrics' shapes are known: no eval_shape, which would trace the update twice)
        rates = sched.get("rates")
        agent, upd = jax.lax.cond(
            jnp.any(ready),
            lambda a: jax.vmap(self.sac_updates, in_axes=(0, 0, 0, 0, None, 0))(
                a, ts.replay, k_upd, ready, sched["hot"], rates),
            lambda a: (a, {k: jnp.zeros(ready.shape, jnp.float32) for k in sac.METRICS}),
            ts.agent)
        return ts.replace(agent=agent), {**ep, **upd, "updated": ready}

    def chunk_program(self, ts, sched: dict | None = None):
        """One chunk of every seed; `sched`: `schedule()` (default: this config's, as constants)."""
        TRACES["chunk"] += 1      # Python side effect: runs only while tracing
        sched = self.schedule() if sched is None else sched
        ts, per = jax.lax.scan(lambda t, _: self._iteration(t, sched), ts, None,
                               length=self.iterations)
        updated = per.pop("updated")                       # (iterations, seeds)
        metrics = {k: jnp.sum(per[k], axis=0) for k in ("episodes", "return_sum", "success",
                                                          "collision", "timeout", "length_sum",
                                                          "path_sum")}
        n = jnp.maximum(jnp.sum(updated, axis=0), 1)
        for k in sac.METRICS:
            if k in per:
                mean = jnp.sum(jnp.where(updated, per[k], 0.0), axis=0) / n
                metrics[k] = jnp.where(jnp.any(updated, axis=0), mean, jnp.nan)
            else:
                metrics[k] = jnp.full(updated.shape[1:], jnp.nan)
        metrics["updates"] = ts.agent.updates
        metrics["env_steps"] = ts.env_steps
        if self.mesh is not None:
            ts = jax.lax.with_sharding_constraint(ts, self.state_shardings(ts))
        return ts, metrics

    def seed_keys(self) -> jax.Array:
        """Agent i's key is PRNGKey(seed + i): agent i of a multi-seed run = a single-seed run
        with seed + i."""
        return jnp.stack([jax.random.PRNGKey(self.cfg.seed + i) for i in range(self.cfg.seeds)])

    def init(self, init_params: dict | None = None) -> TrainState:
        """Fresh state of all seeds, created directly on its devices; `init_params`
        ({"encoder", "actor"}, e.g. from policies.load_pretrained) replaces those parts."""
        keys = self.seed_keys()
        if "init" not in self.compiled:
            # Explicit out_shardings commit the state to its devices, exactly as a restored
            # checkpoint is: the chunk then compiles once for both (no recompile on resume).
            fn = jax.vmap(self._init_one, in_axes=(0, None, None, 0, None))
            if self.mesh is None:   # one device for every leaf: no need to trace the state
                env_shardings = shardings = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            else:
                shardings = jax.tree_util.tree_map(lambda a: a.sharding, self.abstract_state())
                env_shardings = shardings.env_state
            self.compiled["reset"] = jax.jit(jax.vmap(self._reset_one),
                                             out_shardings=env_shardings, **self.jit_options)
            self.compiled["init"] = jax.jit(fn, out_shardings=shardings, **self.jit_options)
        # Always the same argument structure (placeholder zeros + flag when there is no
        # pre-trained file), so --init does not compile a second init program.
        use_init = init_params is not None
        if not use_init:
            shapes = jax.eval_shape(self.nets.init, jax.random.PRNGKey(0))
            init_params = {k: jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype),
                                                     shapes[k]) for k in ("encoder", "actor")}
        env_state = self.compiled["reset"](keys)
        return self.compiled["init"](keys, init_params, np.bool_(use_init), env_state,
                                     self.schedule()["hot"].init_alpha)

    def abstract_state(self):
        """Shapes, dtypes and shardings of the state (for checkpoint restore)."""
        abstract = jax.eval_shape(jax.vmap(self._init_one), self.seed_keys())
        if self.mesh is None:
            device = jax.devices()[0]
            return jax.tree_util.tree_map(
                lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype,
                                               sharding=jax.sharding.SingleDeviceSharding(device)),
                abstract)
        shardings = self.state_shardings(abstract)
        return jax.tree_util.tree_map(
            lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)

    @property
    def chunk_fn(self):
        """state -> (state, metrics): the compiled chunk with this config's schedule."""
        if "chunk" not in self.compiled:
            shardings = {}
            if self.mesh is not None:
                # The state leaves exactly as init (and a restore) placed them: left to XLA, an
                # output's sharding comes back normalised (P("seed", "env") over an env axis of
                # size 1 as P("seed")), which jit counts as new and compiles the chunk again
                # for the second chunk. The (seeds,) metrics replicated: readable everywhere.
                state = jax.tree_util.tree_map(lambda a: a.sharding, self.abstract_state())
                shardings["out_shardings"] = (state, NamedSharding(self.mesh, P()))
            self.compiled["chunk"] = jax.jit(self.chunk_program, donate_argnums=0, **shardings,
                                             **self.jit_options)
        return lambda ts, fn=self.compiled["chunk"], sched=self.schedule(): fn(ts, sched)

    def run_chunk(self, ts: TrainState):
        """Advance every seed by one chunk; returns (state, metrics as numpy (seeds,) arrays)."""
        ts, metrics = self.chunk_fn(ts)
        return ts, {k: to_numpy(v) for k, v in metrics.items()}

    # ---- sharding ----------------------------------------------------------------------
    def state_shardings(self, ts):
        """NamedSharding per leaf: seed axis on "seed"; env-batched leaves also on "env"."""
        mesh = self.mesh
        seed_only = NamedSharding(mesh, P("seed"))
        seed_env = NamedSharding(mesh, P("seed", "env"))

        def per(tree, sharding):
            return jax.tree_util.tree_map(lambda _: sharding, tree)

        return ts.replace(agent=per(ts.agent, seed_only), env_state=per(ts.env_state, seed_env),
                          replay=per(ts.replay, seed_env), stats=per(ts.stats, seed_env),
                          key=seed_only, env_steps=seed_only)


_PROGRAMS: dict = {}


def program_key(cfg) -> str:
    """Configs that compile to the same program (fields that only steer Python, or reach the
    programs as arguments, are blanked)."""
    d = cfg.to_dict()
    for name in ("total_steps", "checkpoint_every", "keep_checkpoints", "progress", "seed",
                 "random_steps", "eval_every", "eval_seeds", "eval_episodes", "stop_at_success"):
        d.pop(name, None)      # seed feeds init's keys, random_steps Program.schedule
    # SAC fields marked RUN are always arguments (sac.HotStart); those marked AGENT are with a
    # sweep (every agent's sac.Rates), else constants of the program
    traced = sac_config.marked(sac_config.RUN) + (sac_config.marked(sac_config.AGENT)
                                                  if d.get("sweep") else ())
    d["sac"] = {k: v for k, v in d["sac"].items() if k not in traced}
    d["sweep"] = bool(d.get("sweep"))
    return json.dumps(d, sort_keys=True, default=str)


def clear_programs() -> None:
    """Forget the Programs get_program built (their compiled chunks go with them)."""
    _PROGRAMS.clear()


def cached_programs() -> int:
    """How many Programs get_program holds."""
    return len(_PROGRAMS)


def get_program(cfg, mesh: Mesh | None = None) -> Program:
    """The Program of a config, built once per process: the env, the networks and the compiled
    chunk are reused by every run with an equal config (a resumed run, eval after train)."""
    key = (program_key(cfg), None if mesh is None else (mesh.axis_names, mesh.devices.shape,
                                                         tuple(d.id for d in mesh.devices.flat)))
    prog = _PROGRAMS.get(key)
    if prog is None:
        env = make_env(cfg.world, cfg.env)
        nets = make_networks(cfg.model, env.observation_size["image"])
        prog = Program(cfg=cfg, env=env, nets=nets, mesh=mesh)
        _PROGRAMS[key] = prog
    elif prog.cfg != cfg:
        # Same compiled functions (they read only the fields program_key keeps).
        prog = dataclasses.replace(prog, cfg=cfg)
    return prog


def to_numpy(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable and x.is_fully_replicated:
        return np.asarray(x.addressable_data(0))       # every process holds all of it
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def make_mesh(seeds: int, num_envs: int, devices=None) -> Mesh | None:
    """("seed", "env") mesh over `devices` (default all), or None for a single device.

    Seeds take gcd(seeds, devices) devices; the remaining factor shards the envs and must
    divide `num_envs`.
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if n == 1:
        return None
    seed_dev = math.gcd(seeds, n)
    env_dev = n // seed_dev
    check(num_envs % env_dev == 0,
          f"{n} devices: {seed_dev} take the {seeds} seeds, the other factor {env_dev} must "
          f"divide num_envs={num_envs}; pick num_envs (or seeds) to fit, or limit the devices "
          f"with CUDA_VISIBLE_DEVICES")
    return Mesh(np.asarray(devices).reshape(seed_dev, env_dev), ("seed", "env"))
