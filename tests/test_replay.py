"""Frame-sharing replay: rebuilt stacks equal the env's stacks, across episode ends and ring wrap."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gtrl_jax import replay
from gtrl_common.errors import GTRLError

H, W, C, K = 3, 2, 3, 4


class StackingStream:
    """Numpy stand-in for an env's observation rule: reset repeats its first frame K times,
    each step appends the new frame (newest in the last channels). Every frame is unique."""

    def __init__(self, rng, num_envs):
        self.rng, self.n = rng, num_envs
        self.frames = [[self._frame()] * K for _ in range(num_envs)]
        self.goals = [rng.normal(size=2).astype(np.float32) for _ in range(num_envs)]

    def _frame(self):
        return self.rng.integers(0, 256, size=(H, W, C), dtype=np.uint8)

    def obs(self, e):
        return np.concatenate(self.frames[e][-K:], axis=-1), self.goals[e]

    def step(self, e, end):
        """Advance env e; returns the true next obs; `end` then resets it."""
        self.frames[e] = self.frames[e] + [self._frame()]
        self.goals[e] = self.rng.normal(size=2).astype(np.float32)
        nxt = self.obs(e)
        if end:
            self.frames[e] = [self._frame()] * K
            self.goals[e] = self.rng.normal(size=2).astype(np.float32)
        return nxt


def _run(num_envs, slots, steps, p_end, seed=0):
    rng = np.random.default_rng(seed)
    env = StackingStream(rng, num_envs)
    state = replay.init(num_envs * slots, num_envs, (H, W, C), 2, 2, stack=K)
    insert = jax.jit(replay.insert)
    records = []                        # per step: list over envs of the transition dict
    for _ in range(steps):
        obs = [env.obs(e) for e in range(num_envs)]
        action = rng.normal(size=(num_envs, 2)).astype(np.float32)   # unique -> transition id
        reward = rng.normal(size=num_envs).astype(np.float32)
        done = rng.random(num_envs) < p_end
        terminal = done & (rng.random(num_envs) < 0.5)
        nxt = [env.step(e, done[e]) for e in range(num_envs)]
        state = insert(
            state,
            {"image": np.stack([o[0] for o in obs]), "goal": np.stack([o[1] for o in obs])},
            action, reward,
            {"image": np.stack([o[0] for o in nxt]), "goal": np.stack([o[1] for o in nxt])},
            terminal, done)
        records.append([dict(obs=obs[e], next=nxt[e], action=action[e], reward=reward[e],
                             terminal=terminal[e], done=done[e]) for e in range(num_envs)])
    return state, records


def _expected_valid(records, e, slots):
    """Transitions of env e whose frames s_{t-K}..s_t all lie in its last `slots` slots."""
    stream = []                         # (kind, record, step) per slot, oldest first
    t = 0
    new_episode = True
    for rec in (r[e] for r in records):
        if new_episode:
            stream.append(("first", None, 0))
            t = 0
        t += 1
        stream.append(("transition", rec, t))
        new_episode = rec["done"]
    live = stream[-slots:]
    valid = []
    for i, (kind, rec, t) in enumerate(live):
        if kind == "transition" and i >= min(t, K):
            valid.append(rec)
    return valid


@pytest.mark.parametrize("num_envs,slots,steps,p_end", [(1, 64, 40, 0.15), (3, 16, 70, 0.2),
                                                        (2, 12, 50, 0.6)])
def test_rebuilt_stacks_equal_env_stacks(num_envs, slots, steps, p_end):
    state, records = _run(num_envs, slots, steps, p_end)
    expected = [rec for e in range(num_envs) for rec in _expected_valid(records, e, slots)]
    assert int(replay.size(state)) == len(expected)
    by_action = {tuple(rec["action"]): rec for rec in expected}
    batch = jax.jit(replay.sample, static_argnums=2)(state, jax.random.PRNGKey(1), 512)
    seen = set()
    for i in range(512):
        rec = by_action.get(tuple(np.asarray(batch.action[i])))
        assert rec is not None, "sampled a transition that is overwritten or not a transition"
        seen.add(tuple(rec["action"]))
        np.testing.assert_array_equal(batch.obs["image"][i], rec["obs"][0])
        np.testing.assert_array_equal(batch.obs["goal"][i], rec["obs"][1])
        np.testing.assert_array_equal(batch.next_obs["image"][i], rec["next"][0])
        np.testing.assert_array_equal(batch.next_obs["goal"][i], rec["next"][1])
        assert float(batch.reward[i]) == rec["reward"]
        assert float(batch.terminal[i]) == float(rec["terminal"])
    # Uniform over valid transitions: with 512 draws nearly every one of them shows up.
    assert len(seen) >= 0.9 * len(expected)


def test_episode_boundary_stacks_repeat_first_frame():
    state, records = _run(1, 64, 30, 0.3, seed=3)
    firsts = [r[0] for i, r in enumerate(records) if i == 0 or records[i - 1][0]["done"]]
    assert len(firsts) >= 3
    batch = replay.sample(state, jax.random.PRNGKey(0), 2048)
    ids = {tuple(np.asarray(a)) for a in batch.action}
    rec = next(r for r in firsts if tuple(r["action"]) in ids)
    i = [tuple(np.asarray(a)) for a in batch.action].index(tuple(rec["action"]))
    img = np.asarray(batch.obs["image"][i])
    for k in range(1, K):               # all K frames of a first observation are the same
        np.testing.assert_array_equal(img[..., k * C:(k + 1) * C], img[..., :C])


@pytest.mark.slow                        # a statistical test: many sampling calls (~8 s)
def test_uniform_sampling_frequencies():
    state, records = _run(2, 20, 30, 0.1, seed=5)
    n = int(replay.size(state))
    batch = replay.sample(state, jax.random.PRNGKey(2), 20000)
    _, counts = np.unique(np.asarray(batch.action[:, 0]), return_counts=True)
    assert len(counts) == n
    expected = 20000 / n
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))


def test_vmap_over_seeds_and_memory():
    states = jax.vmap(lambda _: replay.init(100, 2, (H, W, C), 2, 2))(jnp.arange(3))
    assert states.frames.shape == (3, 2, 50, H, W, C)
    one = replay.init(100, 2, (H, W, C), 2, 2)
    per_slot = H * W * C + 4 * 2 + 4 * 2 + 4 + 1 + 4
    assert replay.nbytes(one) == 100 * per_slot + 2 * (4 + 4 + 1)
    # 100 k slots of 160x120 RGB: frames dominate and the total stays under 6 GB.
    abstract = jax.eval_shape(lambda: replay.init(100_000, 1, (120, 160, 3), 2, 2))
    total = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(abstract))
    assert 5.76e9 <= total < 6.0e9


def test_bad_sizes_raise():
    with pytest.raises(GTRLError, match="too small"):
        replay.init(10, 4, (H, W, C), 2, 2)
    with pytest.raises(GTRLError, match="num_envs"):
        replay.init(10, 0, (H, W, C), 2, 2)
