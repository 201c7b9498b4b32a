"""The scripted expert: its planner against an independent Dijkstra, its action mapping, and
that it actually reaches goals in a small world (open_room, smoke-preset env)."""
import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make_env
from envs.expert import Expert, ExpertConfig, noisy_action
from eval.evaluate import evaluate_expert
from gtrl_common.errors import GTRLError
from gtrl_jax.compile_options import fast_compile_options

SMALL_ENV = dict(image_width=16, image_height=12, max_steps=30, goal_min_distance=1.0,
                 goal_max_distance=3.0)


@pytest.fixture(scope="module")
def env():
    return make_env("open_room", **SMALL_ENV)


@pytest.fixture(scope="module")
def expert(env):
    return Expert(env, ExpertConfig(resolution=0.2))


def dijkstra(cost, res, goal_rc):
    """Reference cost-to-go: Dijkstra on the same 8-connected graph (edge = length x mean cost)."""
    ny, nx = cost.shape
    dist = np.full(cost.shape, np.inf)
    dist[goal_rc] = 0.0
    heap = [(0.0, goal_rc)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < ny and 0 <= cc < nx:
                    nd = d + res * math.hypot(dr, dc) * 0.5 * (cost[r, c] + cost[rr, cc])
                    if nd < dist[rr, cc]:
                        dist[rr, cc] = nd
                        heapq.heappush(heap, (nd, (rr, cc)))
    return dist


def test_field_matches_dijkstra(expert):
    goal = jnp.array([1.3, -0.7])
    field = np.asarray(expert.field(goal))
    row, col = (int(v) for v in expert.cell_of(goal))
    ref = dijkstra(np.asarray(expert.cost, np.float64), expert.cfg.resolution, (row, col))
    np.testing.assert_allclose(field, ref, rtol=1e-5, atol=1e-4)


def test_action_is_normalised_inverse_of_env_command(env, expert):
    @jax.jit
    def probe(key):
        state = env.reset(key)
        field = expert.field(state.info["goal_xy"])
        v, omega = expert.command(field, state.info["pose"], state.info["goal_xy"])
        a = expert.action(field, state.info["pose"], state.info["goal_xy"])
        return jnp.stack([v, omega]), a, jnp.stack(env.command(a))

    for seed in range(3):
        vw, a, ev = probe(jax.random.PRNGKey(seed))
        assert a.shape == (2,) and bool(jnp.all(jnp.abs(a) <= 1.0))
        np.testing.assert_allclose(ev, vw, atol=1e-5)


def test_noisy_action_keeps_range_and_changes_action():
    clean = jnp.array([0.9, -0.95])
    noisy = noisy_action(jax.random.PRNGKey(0), clean, 0.5)
    assert bool(jnp.all(jnp.abs(noisy) <= 1.0)) and not np.allclose(noisy, clean)
    np.testing.assert_array_equal(noisy_action(jax.random.PRNGKey(0), clean, 0.0), clean)


@pytest.mark.slow
def test_expert_reaches_goals(env, expert):
    res = evaluate_expert(env, expert, "open_room", num_seeds=2, episodes=6, batch=12,
                          jit_options=fast_compile_options(True))
    assert res["summary"]["success"]["mean"] >= 11 / 12, res["per_seed"]
    assert res["summary"]["collision"]["mean"] == 0.0


def test_bad_config_is_a_clear_error(env):
    with pytest.raises(GTRLError, match="resolution"):
        ExpertConfig(resolution=0.0)
    with pytest.raises(GTRLError, match="ExpertConfig"):
        Expert(env, cfg={"resolution": 0.1})
