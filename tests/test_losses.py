"""SAC loss arithmetic on hand-made batches with tiny hand-written networks."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gtrl_jax import distributions, losses, sac
from gtrl_jax.replay import Batch
from gtrl_jax.sac_config import SACConfig


class TinyNets:
    """Linear stand-ins with the Networks interface: latent = goal @ W (image ignored)."""

    @staticmethod
    def encode(params, obs):
        return obs["goal"] @ params["encoder"]["w"]

    @staticmethod
    def actor(params, latent):
        p = params["actor"]
        return latent @ p["wm"], jnp.broadcast_to(p["log_std"], latent.shape[:-1] + (2,))

    @staticmethod
    def critic(params, obs, action, latent=None):
        if latent is None:                      # separate layout: the critic's own encoder
            latent = obs["goal"] @ params["critic_encoder"]["w"]
        c = params["critic"]
        x = jnp.concatenate([latent, action], -1)
        return x @ c["v1"] + c["b1"], x @ c["v2"] + c["b2"]


def tiny_params(key):
    k = jax.random.split(key, 6)
    return {"encoder": {"w": jax.random.normal(k[0], (2, 2))},
            "critic_encoder": {"w": jax.random.normal(k[1], (2, 2))},
            "actor": {"wm": jax.random.normal(k[2], (2, 2)), "log_std": jnp.array([-0.5, -1.0])},
            "critic": {"v1": jax.random.normal(k[3], (4,)), "b1": jnp.array(0.3),
                       "v2": jax.random.normal(k[4], (4,)), "b2": jnp.array(-0.2)}}


def hand_batch():
    obs = {"image": jnp.zeros((3, 2, 2, 4), jnp.uint8),
           "goal": jnp.array([[0.1, 0.5], [0.9, -0.3], [0.4, 0.4]])}
    nxt = {"image": jnp.zeros((3, 2, 2, 4), jnp.uint8),
           "goal": jnp.array([[0.2, 0.4], [0.7, -0.1], [-0.5, 0.2]])}
    # transition 0: ordinary step, 1: collision (terminal), 2: time-out (truncated, not terminal)
    return Batch(obs=obs, action=jnp.array([[0.5, -0.2], [-0.9, 0.1], [0.0, 0.7]]),
                 reward=jnp.array([1.0, -100.0, 0.5]), terminal=jnp.array([0.0, 1.0, 0.0]),
                 next_obs=nxt)


def test_td_target_hand_values():
    y = losses.td_target(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 1.0, 0.0]),
                         jnp.array([5.0, 5.0, 5.0]), jnp.array([4.0, 6.0, 3.0]),
                         jnp.array([0.5, 0.5, -1.0]), 0.2, 0.9)
    np.testing.assert_allclose(y, [1 + 0.9 * (4 - 0.1), 2.0, 3 + 0.9 * (3 + 0.2)], rtol=1e-6)


def test_twin_mse_policy_objective_hand_values():
    assert float(losses.twin_mse(jnp.array([1.0, 2.0]), jnp.array([2.0, 2.0]),
                                 jnp.array([1.0, 1.0]))) == pytest.approx(1.5)
    # mean(0.5 * [1, -2] - min([3, 0], [1, 4])) = mean([0.5 - 1, -1 - 0]) = -0.75
    assert float(losses.policy_objective(jnp.array([1.0, -2.0]), jnp.array([3.0, 0.0]),
                                         jnp.array([1.0, 4.0]), 0.5)) == pytest.approx(-0.75)


def test_temperature_loss_value_and_direction():
    logp = jnp.array([3.0, 1.0])               # entropy -2 on average, target -2 ... shift it
    loss = losses.temperature_loss(jnp.array(0.7), logp, -2.0)
    assert float(loss) == pytest.approx(-0.7 * ((3 - 2) + (1 - 2)) / 2)
    # Entropy below the target (log pi > -H_target = 2) -> d loss / d log_alpha < 0 -> alpha grows.
    g = jax.grad(losses.temperature_loss)(jnp.array(0.0), jnp.array([3.0, 3.0]), -2.0)
    assert float(g) == pytest.approx(-1.0)
    g = jax.grad(losses.temperature_loss)(jnp.array(0.0), jnp.array([0.0, 1.0]), -2.0)
    assert float(g) == pytest.approx(1.5)      # entropy above target -> alpha shrinks
    # No gradient flows into log pi through the temperature loss.
    assert float(jax.grad(lambda l: losses.temperature_loss(0.3, l, -2.0).sum())(logp).sum()) == 0


def test_polyak_hand_values():
    target = {"a": jnp.array([1.0, 2.0]), "b": {"c": jnp.array(10.0)}}
    online = {"a": jnp.array([3.0, 2.0]), "b": {"c": jnp.array(0.0)}}
    out = losses.polyak(target, online, 0.1)
    np.testing.assert_allclose(out["a"], [1.2, 2.0], rtol=1e-6)
    np.testing.assert_allclose(out["b"]["c"], 9.0, rtol=1e-6)


@pytest.mark.parametrize("layout", ["shared", "separate"])
def test_critic_loss_masks_terminals_and_bootstraps_timeouts(layout):
    nets, params, batch = TinyNets(), tiny_params(jax.random.PRNGKey(0)), hand_batch()
    target_params = jax.tree_util.tree_map(lambda x: x + 0.25,
                                           {k: params[k] for k in losses.critic_keys(layout)})
    key, alpha, gamma = jax.random.PRNGKey(7), 0.3, 0.99
    ckeys = losses.critic_keys(layout)
    loss, aux = losses.critic_loss({k: params[k] for k in ckeys}, params, target_params, alpha,
                                   batch, key, nets, gamma, layout)
    # Independent numpy recomputation: a' from the current actor with the same key.
    p = jax.tree_util.tree_map(np.asarray, params)
    tp = {**p, **jax.tree_util.tree_map(np.asarray, target_params)}
    g_next = np.asarray(batch.next_obs["goal"])
    mean = (g_next @ p["encoder"]["w"]) @ p["actor"]["wm"]
    a_next, logp_next = distributions.sample(key, jnp.asarray(mean),
                                             jnp.broadcast_to(params["actor"]["log_std"], (3, 2)))
    enc = "encoder" if layout == "shared" else "critic_encoder"
    x = np.concatenate([g_next @ tp[enc]["w"], np.asarray(a_next)], -1)
    soft = np.minimum(x @ tp["critic"]["v1"] + tp["critic"]["b1"],
                      x @ tp["critic"]["v2"] + tp["critic"]["b2"]) - alpha * np.asarray(logp_next)
    r = np.asarray(batch.reward)
    expected_y = np.array([r[0] + gamma * soft[0], r[1], r[2] + gamma * soft[2]])
    np.testing.assert_allclose(aux["target"], expected_y, rtol=1e-5)
    assert float(aux["target"][1]) == -100.0           # collision: exactly the reward
    xo = np.concatenate([np.asarray(batch.obs["goal"]) @ p[enc]["w"], np.asarray(batch.action)], -1)
    q1 = xo @ p["critic"]["v1"] + p["critic"]["b1"]
    q2 = xo @ p["critic"]["v2"] + p["critic"]["b2"]
    expected = np.mean((q1 - expected_y) ** 2) + np.mean((q2 - expected_y) ** 2)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_gradient_routing_per_layout():
    nets, params, batch = TinyNets(), tiny_params(jax.random.PRNGKey(1)), hand_batch()
    key = jax.random.PRNGKey(3)
    # shared: the actor loss must not reach the encoder; the critic loss must.
    g = jax.grad(lambda sub: losses.actor_loss(sub, params, 0.2, batch.obs, key, nets,
                                               "shared")[0])({"encoder": params["encoder"],
                                                              "actor": params["actor"]})
    assert float(jnp.abs(g["encoder"]["w"]).sum()) == 0.0
    assert float(jnp.abs(g["actor"]["wm"]).sum()) > 0.0
    g = jax.grad(lambda sub: losses.critic_loss(sub, params, params, 0.2, batch, key, nets,
                                                0.99, "shared")[0])(
        {k: params[k] for k in losses.critic_keys("shared")})
    assert float(jnp.abs(g["encoder"]["w"]).sum()) > 0.0
    # separate: the actor loss trains the actor's encoder.
    g = jax.grad(lambda sub: losses.actor_loss(sub, params, 0.2, batch.obs, key, nets,
                                               "separate")[0])(
        {k: params[k] for k in losses.actor_keys("separate")})
    assert float(jnp.abs(g["encoder"]["w"]).sum()) > 0.0
    assert losses.actor_keys("separate") == ("encoder", "actor")
    assert losses.critic_keys("separate") == ("critic", "critic_encoder")


@pytest.mark.parametrize("layout", ["shared", "separate"])
def test_sac_update_moves_targets_by_tau_and_is_deterministic(layout):
    nets, params, batch = TinyNets(), tiny_params(jax.random.PRNGKey(2)), hand_batch()
    h = SACConfig(tau=0.1, target_entropy=-2.0)
    state = sac.init_state(params, h, layout)
    step = jax.jit(lambda s, b, k: sac.update(s, b, k, nets, h, layout))
    new, metrics = step(state, batch, jax.random.PRNGKey(5))
    again, _ = step(state, batch, jax.random.PRNGKey(5))
    jax.tree_util.tree_map(np.testing.assert_array_equal, new, again)
    for k in losses.critic_keys(layout):
        expected = jax.tree_util.tree_map(lambda t, o: 0.9 * t + 0.1 * o,
                                          state.target_params[k], new.params[k])
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6),
                               new.target_params[k], expected)
        # online critic params did move (Adam's first step moves every leaf with a gradient)
        assert any(float(jnp.abs(a - b).max()) > 0 for a, b in zip(
            jax.tree_util.tree_leaves(new.params[k]), jax.tree_util.tree_leaves(params[k])))
    assert int(new.updates) == 1
    assert set(metrics) >= {"critic_loss", "actor_loss", "alpha_loss", "alpha", "q", "entropy"}
    # alpha steps against the sign of mean(log pi + target_entropy): Adam's first step is -lr*sign.
    logp_sign = np.sign(-float(metrics["entropy"]) + h.target_entropy)
    np.testing.assert_allclose(float(new.log_alpha - state.log_alpha), h.alpha_lr * logp_sign,
                               rtol=1e-3)
    if layout == "shared":
        assert "critic_encoder" not in new.target_params


class CountingNets(TinyNets):
    """TinyNets that count encoder passes at trace time."""
    passes = 0

    @classmethod
    def encode(cls, params, obs):
        cls.passes += 1
        return TinyNets.encode(params, obs)


def _batch(key):
    k = jax.random.split(key, 4)
    obs = {"image": jnp.zeros((4, 1, 1, 1), jnp.uint8), "goal": jax.random.normal(k[0], (4, 2))}
    nxt = {"image": jnp.zeros((4, 1, 1, 1), jnp.uint8), "goal": jax.random.normal(k[1], (4, 2))}
    return Batch(obs=obs, action=jax.random.uniform(k[2], (4, 2), minval=-1, maxval=1),
                 reward=jax.random.normal(k[3], (4,)), next_obs=nxt,
                 terminal=jnp.array([0.0, 1.0, 0.0, 0.0]))


@pytest.mark.slow                        # two whole SAC-update compiles (~13 s)
@pytest.mark.parametrize("two_passes, expected", [(False, 4), (True, 2)])
def test_two_encoder_passes_per_update(two_passes, expected):
    """Shared layout: the reference update encodes 4 times (s' online for the next action, s'
    target, s for Q, s again for the actor); two_passes encodes s' once (target) and s once."""
    h = SACConfig(two_encoder_passes=two_passes)
    state = sac.init_state(tiny_params(jax.random.PRNGKey(0)), h, "shared")
    CountingNets.passes = 0
    new, metrics = jax.jit(lambda st: sac.update(st, _batch(jax.random.PRNGKey(1)),
                                                 jax.random.PRNGKey(2), CountingNets, h,
                                                 "shared"))(state)
    assert CountingNets.passes == expected
    assert all(np.isfinite(float(v)) for v in metrics.values())
    if two_passes:   # the next action comes from the target latent: with target == online at
        ref_state = sac.init_state(tiny_params(jax.random.PRNGKey(0)), SACConfig(), "shared")
        ref, _ = sac.update(ref_state, _batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2),
                            TinyNets, SACConfig(), "shared")
        # init (the target copies the online critic) the critic step is the same computation
        np.testing.assert_allclose(new.params["critic"]["v1"], ref.params["critic"]["v1"], rtol=1e-5)


def test_behaviour_term_of_the_actor_loss_hand_value():
    """bc_weight w adds w * mean|min Q| * mean ||tanh(mu) - a||^2 (TD3+BC), computed here by hand."""
    params = tiny_params(jax.random.PRNGKey(5))
    batch = _batch(jax.random.PRNGKey(6))
    key = jax.random.PRNGKey(7)
    plain, _ = losses.actor_loss({"actor": params["actor"]}, params, 0.3,
                                 batch.obs, key, TinyNets, "shared")
    with_bc, _ = losses.actor_loss({"actor": params["actor"]}, params, 0.3, batch.obs, key,
                                   TinyNets, "shared", None, 0.4, batch.action)
    latent = TinyNets.encode(params, batch.obs)
    mean, log_std = TinyNets.actor(params, latent)
    action, _ = distributions.sample(key, mean, log_std)
    q1, q2 = TinyNets.critic(params, batch.obs, action, latent)
    want = 0.4 * np.mean(np.abs(np.minimum(q1, q2))) * np.mean(
        np.sum((np.tanh(np.asarray(mean)) - np.asarray(batch.action)) ** 2, axis=-1))
    np.testing.assert_allclose(float(with_bc - plain), want, rtol=1e-5)
    # the weight fades: after actor_delay + bc_decay updates the update equals plain SAC
    h = SACConfig(bc_weight=0.4, bc_decay=10)
    state = sac.init_state(params, h, "shared").replace(updates=jnp.int32(10))
    a, _ = sac.update(state, batch, key, TinyNets, h, "shared")
    b, _ = sac.update(sac.init_state(params, SACConfig(), "shared").replace(updates=jnp.int32(10)),
                      batch, key, TinyNets, SACConfig(), "shared")
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6), a.params, b.params)


def test_actor_delay_trains_only_the_critic_heads_in_the_shared_layout():
    """Hot-start warm-up: for actor_delay updates the actor, α and (shared layout) the encoder
    keep their values while the Q heads learn; afterwards everything moves."""
    h = SACConfig(actor_delay=2)
    state = sac.init_state(tiny_params(jax.random.PRNGKey(8)), h, "shared")
    batch = _batch(jax.random.PRNGKey(9))
    step = jax.jit(lambda st, k: sac.update(st, batch, k, TinyNets, h, "shared"))
    s1, _ = step(state, jax.random.PRNGKey(1))
    for part in ("actor", "encoder"):
        jax.tree.map(np.testing.assert_array_equal, s1.params[part], state.params[part])
    assert float(s1.log_alpha) == float(state.log_alpha)
    assert not np.allclose(s1.params["critic"]["v1"], state.params["critic"]["v1"])
    s2, _ = step(s1, jax.random.PRNGKey(2))
    s3, _ = step(s2, jax.random.PRNGKey(3))                 # updates 0, 1 frozen; 2 moves
    assert not np.allclose(s3.params["actor"]["wm"], state.params["actor"]["wm"])
    assert not np.allclose(s3.params["encoder"]["w"], state.params["encoder"]["w"])


def test_hot_start_numbers_as_arguments_step_like_the_fixed_ones():
    """sac.update with a traced HotStart (one program for GoT-SAC and GTRL) takes the steps of
    the SACConfig that holds those numbers, hot start and plain alike."""
    params = tiny_params(jax.random.PRNGKey(10))
    batch = _batch(jax.random.PRNGKey(11))
    plain = SACConfig()
    hot_h = SACConfig(actor_delay=1, bc_weight=0.4, bc_decay=3)
    step = jax.jit(lambda st, k, hot: sac.update(st, batch, k, TinyNets, plain, "shared", hot))
    for h in (plain, hot_h):
        fixed = jax.jit(lambda st, k, h=h: sac.update(st, batch, k, TinyNets, h, "shared"))
        a = b = sac.init_state(params, h, "shared")
        for i in range(3):                    # a frozen update, then the fading behaviour term
            k = jax.random.PRNGKey(20 + i)
            a, _ = fixed(a, k)
            b, _ = step(b, k, sac.hot_start(h))
            jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
                         a.params, b.params)
    # the hot start did change the steps (else this test could not fail)
    c = sac.init_state(params, plain, "shared")
    c, _ = step(c, jax.random.PRNGKey(20), sac.hot_start(hot_h))
    assert np.array_equal(c.params["actor"]["wm"], params["actor"]["wm"])
    assert sac.init_state(params, plain, "shared", init_alpha=0.05).log_alpha == \
        pytest.approx(np.log(0.05))


def test_rates_as_arguments_step_like_the_fixed_ones_and_scale_the_step():
    """sac.update with traced Rates (a sweep's per-agent numbers) takes the steps of the
    SACConfig that holds them; Adam's step is linear in its learning rate, so twice the rate
    moves each parameter twice as far from the same state, and γ/τ reach the update."""
    params = tiny_params(jax.random.PRNGKey(30))
    batch = _batch(jax.random.PRNGKey(31))
    plain = SACConfig()
    step = jax.jit(lambda st, k, r: sac.update(st, batch, k, TinyNets, plain, "shared", rates=r))
    for h in (plain, SACConfig(actor_lr=3e-4, critic_lr=2e-3, alpha_lr=1e-3, gamma=0.9,
                               tau=0.05)):
        fixed = jax.jit(lambda st, k, h=h: sac.update(st, batch, k, TinyNets, h, "shared"))
        a = b = sac.init_state(params, h, "shared")
        for i in range(3):
            k = jax.random.PRNGKey(40 + i)
            a, ma = fixed(a, k)
            b, mb = step(b, k, sac.rates(h))
            jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
                         (a.params, a.target_params, a.log_alpha), (b.params, b.target_params,
                                                                    b.log_alpha))
            np.testing.assert_allclose(ma["critic_loss"], mb["critic_loss"], rtol=1e-6)
    s0 = sac.init_state(params, plain, "shared")
    key = jax.random.PRNGKey(50)
    one, _ = step(s0, key, sac.rates(plain))
    two, _ = step(s0, key, sac.rates(plain, actor_lr=2e-3, critic_lr=2e-3, alpha_lr=2e-4))
    for part in ("actor", "critic", "encoder"):
        # (to the float32 rounding of a parameter of size ~2: 2.4e-7)
        jax.tree.map(lambda p, x, y: np.testing.assert_allclose(y - p, 2 * (x - p), rtol=1e-4,
                                                                atol=5e-7),
                     params[part], one.params[part], two.params[part])
    np.testing.assert_allclose(two.log_alpha - s0.log_alpha, 2 * (one.log_alpha - s0.log_alpha),
                               rtol=1e-4)
    # τ moves the target: with τ = 1 the target critic is the updated online critic
    full, _ = step(s0, key, sac.rates(plain, tau=1.0))
    jax.tree.map(lambda t, o: np.testing.assert_allclose(t, o, rtol=1e-6),
                 full.target_params["critic"], full.params["critic"])
    # and γ the critic loss (the TD target's bootstrap term)
    _, m9 = step(s0, key, sac.rates(plain, gamma=0.5))
    _, m1 = step(s0, key, sac.rates(plain))
    assert float(m9["critic_loss"]) != pytest.approx(float(m1["critic_loss"]), rel=1e-3)
