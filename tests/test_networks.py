"""Actor, twin critic, both critic layouts, gradients, complexity counts and `gtrl info`."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpy_reference as ref
from gtrl_jax import complexity
from gtrl_common.errors import GTRLError
from gtrl_jax.networks import make_networks
from model_spec import spec
from test_encoders import TINY, random_obs, rel_err
from cli.main import main as gtrl


@pytest.fixture(scope="module", params=["shared", "separate"])
def bundle(request):
    cfg = spec(**{**TINY, "critic_layout": request.param})
    nets = make_networks(cfg.model, cfg.image_shape)
    return cfg, nets, nets.init(jax.random.PRNGKey(0))


def test_param_tree_and_init_determinism(bundle):
    cfg, nets, params = bundle
    want = {"encoder", "actor", "critic"}
    want |= {"critic_encoder"} if cfg.critic_layout == "separate" else set()
    assert set(params) == want
    assert set(params["actor"]) == {"hidden_0", "mean", "log_std"}
    assert set(params["critic"]) == {"q1", "q2"}
    assert set(params["critic"]["q1"]) == {"hidden_0", "hidden_1", "out"}
    jax.tree.map(np.testing.assert_array_equal, params, nets.init(jax.random.PRNGKey(0)))
    if cfg.critic_layout == "separate":
        assert "conv_0" in params["critic_encoder"]  # reference: a ConvNet critic


def test_twin_q_shapes_and_reference(bundle):
    cfg, nets, params = bundle
    obs = random_obs(cfg, 3, 0)
    action = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 2)), jnp.float32)
    latent = nets.encode(params, obs)
    q1, q2 = nets.critic(params, obs, action, latent=latent)
    assert q1.shape == q2.shape == (3,)
    assert not np.allclose(q1, q2)  # independently initialised heads
    if cfg.critic_layout == "shared":
        critic_latent = latent
        np.testing.assert_array_equal(nets.critic(params, obs, action)[0], q1)  # latent=None encodes
    else:
        critic_latent = ref.convnet(params["critic_encoder"], np.asarray(obs["image"]),
                                    np.asarray(obs["goal"]), cfg)
        # The separate critic ignores a passed latent.
        np.testing.assert_array_equal(nets.critic(params, obs, action, latent=latent * 0)[0], q1)
    want = ref.critic(params["critic"], critic_latent, action, cfg)
    assert rel_err(q1, want[0]) < 1e-5 and rel_err(q2, want[1]) < 1e-5
    with pytest.raises(GTRLError):
        nets.critic(params, obs, action[:, :1], latent=latent)


def test_actor_matches_reference_and_clips_log_std(bundle):
    cfg, nets, params = bundle
    latent = jnp.asarray(np.random.default_rng(1).normal(size=(4, nets.latent_dim)), jnp.float32)
    mean, log_std = nets.actor(params, latent)
    want_mean, want_log_std = ref.actor(params["actor"], latent, cfg)
    assert mean.shape == log_std.shape == (4, 2)
    assert rel_err(mean, want_mean) < 1e-5 and rel_err(log_std, want_log_std) < 1e-5
    for bias, clipped in ((100.0, cfg.log_std_max), (-100.0, cfg.log_std_min)):
        p = jax.tree.map(lambda x: x, params)
        p["actor"] = {**p["actor"], "log_std": {**p["actor"]["log_std"],
                                                "bias": jnp.full((2,), bias)}}
        np.testing.assert_array_equal(nets.actor(p, latent)[1], clipped)


def test_actions(bundle):
    cfg, nets, params = bundle
    obs = random_obs(cfg, 5, 2)
    act = nets.deterministic_action(params, obs)
    mean, _ = nets.policy(params, obs)
    np.testing.assert_allclose(act, np.tanh(np.asarray(mean)), rtol=1e-6)
    sample = jax.jit(nets.sample_action)
    a, logp = sample(params, obs, jax.random.PRNGKey(0))
    assert a.shape == (5, 2) and logp.shape == (5,)
    assert np.all(np.abs(np.asarray(a)) <= 1.0) and np.all(np.isfinite(np.asarray(logp)))
    np.testing.assert_array_equal(a, sample(params, obs, jax.random.PRNGKey(0))[0])
    assert not np.array_equal(a, sample(params, obs, jax.random.PRNGKey(1))[0])


def test_gradient_routing(bundle):
    """Shared: the critic loss trains the encoder through a live latent and not through a
    stop-gradient one. Separate: the critic loss trains only the critic's own encoder."""
    cfg, nets, params = bundle
    obs = random_obs(cfg, 2, 3)
    action = jnp.zeros((2, 2))

    def critic_loss(p, stop):
        latent = nets.encode(p, obs)
        latent = jax.lax.stop_gradient(latent) if stop else latent
        q1, q2 = nets.critic(p, obs, action, latent=latent)
        return jnp.sum(q1 ** 2 + q2 ** 2)

    def norm(tree):
        return float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(tree)))

    grad = jax.jit(jax.grad(critic_loss), static_argnums=1)
    live, stopped = grad(params, False), grad(params, True)
    assert norm(live["critic"]) > 0
    if cfg.critic_layout == "shared":
        assert norm(live["encoder"]) > 0 and norm(stopped["encoder"]) == 0
    else:
        assert norm(live["encoder"]) == 0 and norm(live["critic_encoder"]) > 0


@pytest.mark.parametrize("kind", ["vit", "convnet"])
def test_baseline_networks_build(kind):
    cfg = spec(**{**TINY, "encoder": kind})
    nets = make_networks(cfg.model, cfg.image_shape)
    params = nets.init(jax.random.PRNGKey(1))
    obs = random_obs(cfg, 2, 4)
    latent = nets.encode(params, obs)
    assert latent.shape == (2, nets.latent_dim)
    q1, q2 = nets.critic(params, obs, jnp.zeros((2, 2)), latent=latent)
    assert q1.shape == (2,)
    moved = nets.encode(params, {"image": obs["image"], "goal": obs["goal"] + 1.0})
    assert np.all(np.abs(np.asarray(moved - latent)).max(axis=1) > 1e-3)


def test_make_networks_rejects_bad_input():
    with pytest.raises(GTRLError):
        make_networks({"encoder": "got"}, (12, 16, 6))
    with pytest.raises(GTRLError, match="not divisible"):
        make_networks(spec(**TINY).model, (13, 16, 6))


# --- complexity ------------------------------------------------------------------------------

def test_default_got_param_count_by_hand():
    cfg = spec()  # RGB 160x120, 4 frames, D=32, 2 blocks x 4 heads x 64, MLP 2048
    d, tokens, patch_dim, inner, mlp = 32, 65, 15 * 20 * 3 * 4, 4 * 64, 2048
    block = 2 * 2 * d + d * 3 * inner + (inner * d + d) + (d * mlp + mlp) + (mlp * d + d)
    encoder = (2 * d + d) + (patch_dim * d + d) + tokens * d + 2 * block + 2 * d
    actor = (d * 128 + 128) + (128 * 128 + 128) + 2 * (128 * 2 + 2)
    shapes = jax.eval_shape(make_networks(cfg.model, cfg.image_shape).init, jax.random.PRNGKey(0))
    assert complexity.count_params(shapes["encoder"]) == encoder
    assert complexity.count_params(shapes["actor"]) == actor
    assert encoder + actor == 470_884
    # Reference code's grey 128x160 actor: 396,806 including its unused class token (32) and
    # unused classifier head (LayerNorm 64 + Linear(32->2) 66).
    grey = jax.eval_shape(make_networks(cfg.model, (128, 160, 4)).init, jax.random.PRNGKey(0))
    assert complexity.count_params(grey["encoder"]) + complexity.count_params(grey["actor"]) \
        == 396_806 - 32 - 64 - 66


def test_default_got_macs_by_hand():
    cfg = spec()
    nets = make_networks(cfg.model, cfg.image_shape)
    shapes = jax.eval_shape(nets.init, jax.random.PRNGKey(0))
    params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    obs = {"image": jnp.zeros((1, 120, 160, 12), jnp.uint8), "goal": jnp.zeros((1, 2))}
    t, d, inner, mlp, heads, hd = 65, 32, 256, 2048, 4, 64
    block = t * d * 3 * inner + 2 * heads * t * t * hd + t * inner * d + 2 * t * d * mlp
    embed = 64 * 3600 * d + 2 * d
    all_tokens = embed + 2 * block
    assert complexity.count_macs(lambda p, o: nets.encode(p, o, return_attention=True)[0],
                                 params, obs) == all_tokens == 32_998_464
    # the last block for the goal token alone: q, k, v of every token (q kept for token 0
    # after the projection), its one attention row, its output projection and MLP
    readout = t * d * 3 * inner + 2 * heads * t * hd + inner * d + 2 * d * mlp
    encoder = embed + block + readout
    assert complexity.count_macs(nets.encode, params, obs) == encoder == 21_955_648
    head = d * 128 + 128 * 128 + 2 * 128 * 2
    assert complexity.count_macs(nets.policy, params, obs) == encoder + head
    # the ablation's compile-free numbers: the same MACs, the hand-counted 470,884 parameters
    assert complexity.actor_size(cfg.model, cfg.image_shape) == {"params": 470_884,
                                                                "macs": encoder + head}


def test_convnet_macs_and_xla_flop_convention():
    x, w = jnp.ones((1, 9, 11, 3)), jnp.ones((3, 3, 3, 5))
    conv = lambda x, w: jax.lax.conv_general_dilated(  # noqa: E731
        x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    assert complexity.count_macs(conv, x, w) == 4 * 5 * 5 * (3 * 3 * 3)  # out 4x5x5, 27 MACs each
    a, b = jnp.ones((7, 13)), jnp.ones((13, 5))
    cost = complexity.measure(jnp.dot, a, b)
    assert cost["macs"] == 7 * 13 * 5 and cost["flops"] == 2 * 7 * 13 * 5


def test_gtrl_info_json_and_table(capsys):
    flags = ["--image-height", "12", "--image-width", "16", "--frames", "2", "--grid", "3", "4",
             "--dim", "8", "--heads", "2", "--head-dim", "4", "--mlp-dim", "16",
             "--goal-embed-dim", "4", "--conv-channels", "4", "8", "--conv-kernel", "3",
             "--actor-hidden", "16", "--critic-hidden", "16", "8"]
    assert gtrl(["info", "--model", "got", "--json", *flags]) == 0
    report = json.loads(capsys.readouterr().out)
    cfg = spec(**TINY)
    shapes = jax.eval_shape(make_networks(cfg.model, cfg.image_shape).init, jax.random.PRNGKey(0))
    assert report["params"]["actor"] == complexity.count_params(shapes["encoder"]) + \
        complexity.count_params(shapes["actor"])
    enc = report["per_sample"]["encoder"]
    assert enc["macs"] > 0 and enc["flops"] >= 2 * enc["macs"]
    assert gtrl(["info", "--model", "convnet", "--critic-layout", "separate", *flags]) == 0
    table = capsys.readouterr().out
    assert "critic (obs, a -> q1, q2)" in table and "conv_0" in table
    assert gtrl(["info", "--heads", "0"]) == 2
    assert gtrl(["info", "--grid", "7", "8"]) == 2
    assert "not divisible" in capsys.readouterr().err


@pytest.mark.slow                        # a second (bfloat16) compile of the networks (~10 s)
def test_bfloat16_compute_keeps_float32_params_and_tracks_float32():
    """--model.dtype bfloat16: bf16 matmuls and MLP activation, float32 parameters and outputs;
    the actions follow the float32 model to bf16 precision, and an export runs in float32."""
    import math
    import numpy as np

    from gtrl_jax.export import JaxPolicy
    f32 = spec(**TINY)
    bf16 = spec(**{**TINY, "dtype": "bfloat16"})
    nets32 = make_networks(f32.model, f32.image_shape)
    nets16 = make_networks(bf16.model, bf16.image_shape)
    params = nets32.init(jax.random.PRNGKey(3))
    shapes16 = jax.eval_shape(nets16.init, jax.random.PRNGKey(3))
    assert jax.tree.map(lambda a: (a.shape, a.dtype), shapes16) == \
        jax.tree.map(lambda a: (a.shape, a.dtype), params)           # same float32 tree
    obs = random_obs(f32, 8, 3)
    a32 = np.asarray(nets32.deterministic_action(params, obs))
    a16 = np.asarray(nets16.deterministic_action(params, obs))
    assert a16.dtype == np.float32 and np.max(np.abs(a16 - a32)) < 3e-2
    assert np.max(np.abs(a16 - a32)) > 0          # it really computed in bf16
    twin = JaxPolicy(params, f32.model, f32.image_shape, v_max=1.0, omega_max=math.pi / 2)
    np.testing.assert_allclose(twin.act_normalized(np.asarray(obs["image"][0]),
                                                   np.asarray(obs["goal"][0])), a32[0], atol=1e-6)


def _xla_compiles(fn):
    """fn()'s result and how many XLA programs it compiled (jax's compile log)."""
    import logging
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    log = logging.getLogger("jax._src.dispatch")
    log.addHandler(handler)
    try:
        with jax.log_compiles():
            out = fn()
    finally:
        log.removeHandler(handler)
    return out, sum("Finished XLA compilation" in r.getMessage() for r in records)


def test_init_outside_jit_is_one_program_not_one_per_parameter_shape():
    """Run eagerly, Flax's initialisers compile an XLA program per parameter shape (dozens;
    bench/compile_census.py found ~45 s of a smoke study in them). Sizes no other test uses,
    so that no program of theirs is cached in this process."""
    cfg = spec(**{**TINY, "dim": 20, "head_dim": 10, "mlp_dim": 36, "actor_hidden": (28,),
                  "critic_hidden": (26, 14), "critic_layout": "separate"})
    nets = make_networks(cfg.model, cfg.image_shape)
    params, n = _xla_compiles(lambda: nets.init(jax.random.PRNGKey(7)))
    assert n <= 3, f"{n} XLA compiles for one init"
    assert len(jax.tree.leaves(params)) > 30          # a real parameter tree, drawn ...
    traced = jax.jit(nets.init)(jax.random.PRNGKey(7))  # ... as inside a training program
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
                 params, traced)
    assert jax.tree.map(lambda a: a.shape, jax.eval_shape(nets.init, jax.random.PRNGKey(0))) \
        == jax.tree.map(lambda a: a.shape, params)


def test_quick_compile_options_are_known_and_give_the_same_numbers():
    """gtrl_jax.compile_options: an option this XLA does not know is dropped (it would fail
    every compile), and the quick options give the default program's numbers."""
    from gtrl_jax import compile_options as co
    assert not co.option_known("xla_no_such_option_anywhere", True)
    opts = co.quick_compile()
    assert opts["xla_backend_optimization_level"] == 0
    assert set(opts) <= {"xla_backend_optimization_level", *co.CPU_QUICK}
    cfg = spec(**{**TINY, "encoder": "got"})
    nets = make_networks(cfg.model, cfg.image_shape)
    params = nets.init(jax.random.PRNGKey(0))
    obs = random_obs(cfg, 3, seed=1)
    quick = jax.jit(nets.deterministic_action, compiler_options=opts)(params, obs)
    np.testing.assert_allclose(quick, jax.jit(nets.deterministic_action)(params, obs),
                               rtol=1e-5, atol=1e-6)
