"""Demonstration datasets: save/load round trip, stacks rebuilt exactly as the env stacks frames,
goal/action aligned with their own observation (checked by replaying a collected episode in the
env), and clear errors for missing, empty and corrupt datasets."""
import dataclasses
import functools
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import demonstrations
from gtrl_common.errors import GTRLError
from gtrl_jax.compile_options import fast_compile_options

SMALL_ENV = dict(image_width=16, image_height=12, max_steps=30, goal_min_distance=1.0,
                 goal_max_distance=3.0)
EPISODES, SEED = 16, 7


@functools.lru_cache(maxsize=None)
def tiny_demos_dir() -> str:
    """A real 4-episode open_room dataset, collected once per test session (test_pretrain reuses it)."""
    from envs import make_env
    from envs.expert import Expert, ExpertConfig
    from train.demonstrations import collect
    from gtrl_jax.compile_options import fast_compile_options

    env = make_env("open_room", **SMALL_ENV)
    frames, goal, action, start, stats = collect(env, Expert(env, ExpertConfig(resolution=0.2)),
                                                 "open_room", EPISODES, seed=SEED, batch=EPISODES,
                                                 keep_failed=True, jit_options=fast_compile_options(True))
    out = tempfile.mkdtemp(prefix="gtrl-demos-") + "/demos"
    demonstrations.save(out, frames, goal, action, start,
                        {"world": "open_room", "seed": SEED, "count": EPISODES,
                         "env": dataclasses.asdict(env.config), "collection": stats})
    return out


def synthetic(n_eps=3, length=5, h=4, w=5, c=3):
    rng = np.random.default_rng(0)
    n = n_eps * length
    return (rng.integers(0, 256, (n, h, w, c), dtype=np.uint8), rng.normal(size=(n, 2)).astype(np.float32),
            rng.uniform(-1, 1, (n, 2)).astype(np.float32), np.arange(0, n + 1, length))


def test_round_trip_and_stack_rule(tmp_path):
    frames, goal, action, start = synthetic()
    demonstrations.save(tmp_path / "d", frames, goal, action, start, {"world": "x"})
    d = demonstrations.load(tmp_path / "d")
    np.testing.assert_array_equal(d.frames, frames)
    np.testing.assert_array_equal(d.goal, goal)
    np.testing.assert_array_equal(d.action, action)
    assert (d.steps, d.episodes, d.manifest["world"]) == (15, 3, "x")
    # stack of step 6 (2nd step of episode 1): frames 5, 5, 5, 6 (clamped at the episode start)
    st = d.stacks([6, 9], frames=4)
    np.testing.assert_array_equal(st[0], np.concatenate([frames[5]] * 3 + [frames[6]], axis=-1))
    np.testing.assert_array_equal(st[1], np.concatenate([frames[k] for k in (6, 7, 8, 9)], axis=-1))
    tr, va = demonstrations.split_episodes(d, 0.34, seed=0)
    assert len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == 15 and len(va) == 5


def test_clear_errors(tmp_path):
    with pytest.raises(GTRLError, match="not a folder"):
        demonstrations.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(GTRLError, match="manifest"):
        demonstrations.load(tmp_path / "empty")
    frames, goal, action, start = synthetic()
    with pytest.raises(GTRLError, match="empty"):
        demonstrations.save(tmp_path / "e", frames[:0], goal[:0], action[:0], np.array([0]), {})
    demonstrations.save(tmp_path / "c", frames, goal, action, start, {"world": "x"})
    with pytest.raises(GTRLError, match="not empty"):
        demonstrations.save(tmp_path / "c", frames, goal, action, start, {})
    (tmp_path / "c" / "action.npy").write_bytes(b"garbage")
    with pytest.raises(GTRLError, match="corrupt"):
        demonstrations.load(tmp_path / "c")
    (tmp_path / "c" / "manifest.json").write_text("{nope")
    with pytest.raises(GTRLError, match="corrupt"):
        demonstrations.load(tmp_path / "c")
    with pytest.raises(GTRLError, match=r"\[-1, 1\]"):
        demonstrations.validate(frames, goal, action * 3, start)


@pytest.mark.slow
def test_collected_steps_align_with_their_own_observation():
    d = demonstrations.load(tiny_demos_dir())
    assert d.episodes == EPISODES and d.manifest["seed"] == SEED
    from envs import make_env

    env = make_env("open_room", **SMALL_ENV)
    reset, step = jax.jit(env.reset), jax.jit(env.step, **fast_compile_options(True))
    # episode 0 of collect's first batch starts from this key (see train/demonstrations.py: collect)
    key = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(SEED), 0), EPISODES)[0]
    state = reset(key)
    lo, hi = d.episode_start[0], d.episode_start[1]
    stacks = d.stacks(np.arange(lo, hi), env.config.frames)
    for t in range(hi - lo):
        image = np.asarray(state.obs["image"])
        assert np.mean(image == stacks[t]) > 0.99, f"step {t}: stored stack differs from the env's"
        np.testing.assert_allclose(d.goal[lo + t], state.obs["goal"], atol=1e-4)
        state = step(state, jnp.asarray(d.action[lo + t]))
    assert float(state.done) == 1.0      # the episode ends exactly where the dataset says


def test_collect_cli_errors(tmp_path):
    from cli.main import main

    assert main(["collect", "--world", "open_room", "--episodes", "0", "--out",
                 str(tmp_path / "d")]) == 2
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    assert main(["collect", "--world", "open_room", "--out", str(tmp_path / "full")]) == 2
