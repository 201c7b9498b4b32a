"""Attention perturbation: the rule (gtrl_jax.attention_perturbation), its hook in the GoT / ViT
forward pass (it changes the action exactly when a weight exceeds the threshold) and the
perturbation study (eval.perturbation) on the session's smoke run."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import protocol
from eval.perturbation import offset_evaluation_keys, perturbation_for
from gtrl_common.errors import GTRLError
from gtrl_jax.attention_perturbation import AttentionPerturbation, perturb_attention
from gtrl_jax.networks import make_networks
from model_spec import spec

# As tests/test_encoders.py: 12x16 images, 3x4 grid (T = 13 tokens), D=8, 2 blocks of 2 heads.
TINY = dict(image_height=12, image_width=16, grid=(3, 4), channels=3, frames=2, dim=8, blocks=2,
            heads=2, head_dim=4, mlp_dim=16, goal_embed_dim=4, conv_channels=(4, 8),
            conv_kernel=3, actor_hidden=(16,), critic_hidden=(16, 8))


def random_obs(s, batch, seed):
    rng = np.random.default_rng(seed)
    return {"image": jnp.asarray(rng.integers(0, 256, (batch, *s.image_shape), dtype=np.uint8)),
            "goal": jnp.asarray(rng.uniform(-1, 1, (batch, s.goal_dim)).astype(np.float32))}


def tiny_spec(kind="got", **overrides):
    return spec(**{**TINY, "encoder": kind, **overrides})


@functools.cache
def tiny(kind="got", **overrides):
    """(spec, params) of a tiny model, cached across tests."""
    s = tiny_spec(kind, **overrides)
    return s, make_networks(s.model, s.image_shape).init(jax.random.PRNGKey(0))


def forward(s, params, obs, perturbation=None):
    """(action, attention) of the networks with `perturbation`, jitted as the study runs them."""
    nets = make_networks(s.model, s.image_shape, attention_perturbation=perturbation)

    def fn(p, o):
        return nets.deterministic_action(p, o), nets.encode(p, o, return_attention=True)[1]

    action, attention = jax.jit(fn)(params, obs)
    return np.asarray(action), [np.asarray(a) for a in attention]


# ---------- the rule on small arrays, by hand ----------

def test_average_replaces_by_the_mean_of_the_rest_of_the_row():
    w = np.array([[0.996, 0.002, 0.001, 0.001],      # one essential weight
                  [0.25, 0.25, 0.25, 0.25],          # none: unchanged
                  [0.4, 0.35, 0.15, 0.1]], np.float32)
    out = perturb_attention(w, threshold=0.995, mode="average")
    expected = w.copy()
    expected[0, 0] = (0.002 + 0.001 + 0.001) / 3     # = (1 - 0.996) / 3 for a softmax row
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    # Threshold 0.3: two weights above it in row 2, both replaced by the mean of the others.
    out = perturb_attention(w, threshold=0.3, mode="average")
    np.testing.assert_allclose(out[2], [0.125, 0.125, 0.15, 0.1], rtol=1e-6)
    # A row with every weight above the threshold has nothing to average: zeros.
    np.testing.assert_array_equal(perturb_attention(w[1], threshold=0.2, mode="average"),
                                  np.zeros(4, np.float32))
    # Same values under jit with jax.numpy.
    jitted = jax.jit(lambda a: perturb_attention(a, mode="average", xp=jnp))(jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(jitted), expected, rtol=1e-6)


def test_rule_selects_query_rows():
    a = np.zeros((1, 3, 3), np.float32)
    a[0, :, 1] = 1.0                                  # every row fully on key 1
    readout = AttentionPerturbation("scale", query="readout")(a, np)
    np.testing.assert_allclose(readout[0, :, 1], [0.1, 1, 1], rtol=1e-6)
    everywhere = AttentionPerturbation("scale")(a, np)
    np.testing.assert_allclose(everywhere[0, :, 1], [0.1, 0.1, 0.1], rtol=1e-6)


def test_rule_validation_and_hashing():
    for bad in (dict(mode="zero"), dict(mode="scale", query="goal"), dict(mode="topk", k=0),
                dict(mode="scale", threshold=float("nan")), dict(mode="scale", factor="0.1")):
        with pytest.raises(GTRLError):
            AttentionPerturbation(**bad)
    rule = AttentionPerturbation("scale", blocks=[1])        # a list becomes a tuple: hashable
    assert rule.blocks == (1,) and hash(rule) == hash(AttentionPerturbation("scale", blocks=(1,)))
    assert rule.applies_to(1) and not rule.applies_to(0)


def test_model_checks():
    s_conv = tiny_spec("convnet")
    with pytest.raises(GTRLError, match="no attention"):
        make_networks(s_conv.model, s_conv.image_shape, AttentionPerturbation("scale"))
    s = tiny_spec()
    with pytest.raises(GTRLError, match="out of range"):
        make_networks(s.model, s.image_shape, AttentionPerturbation("scale", blocks=(2,)))
    s_mean = tiny_spec("vit", vit_pool="mean")
    with pytest.raises(GTRLError, match="readout"):
        make_networks(s_mean.model, s_mean.image_shape,
                      AttentionPerturbation("scale", query="readout"))
    with pytest.raises(GTRLError):
        make_networks(s.model, s.image_shape, "scale")


# ---------- the hook in the forward pass ----------

def test_no_selected_block_is_the_unperturbed_program():
    s, params = tiny()
    obs = random_obs(s, 2, 0)

    def jaxpr(perturbation):
        nets = make_networks(s.model, s.image_shape, attention_perturbation=perturbation)
        return str(jax.make_jaxpr(nets.deterministic_action)(params, obs))

    base = jaxpr(None)
    assert jaxpr(AttentionPerturbation("scale", blocks=())) == base
    assert jaxpr(AttentionPerturbation("scale", blocks=(1,))) != base


@pytest.mark.parametrize("kind", ["got", "vit"])
def test_below_threshold_actions_are_bit_identical(kind):
    s, params = tiny(kind)
    obs = random_obs(s, 3, 1)
    action, attention = forward(s, params, obs)
    assert max(a.max() for a in attention) < 0.995      # the tiny random model stays diffuse
    for mode in ("scale", "average"):
        p_action, p_attention = forward(s, params, obs, AttentionPerturbation(mode))
        np.testing.assert_array_equal(p_action, action)
        for a, b in zip(p_attention, attention):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("mode", ["scale", "average"])
def test_above_threshold_changes_exactly_those_weights_and_that_frame(mode):
    s, params = tiny()
    obs = random_obs(s, 3, 1)
    action, attention = forward(s, params, obs)
    block0 = attention[0]
    # Threshold = the second largest weight of block 0: only its largest weight(s) exceed it.
    values = np.unique(block0)
    threshold = float(values[-2])
    fired = block0 > threshold
    frames = fired.any(axis=(1, 2, 3))
    assert 1 <= fired.sum() and frames.sum() == 1
    rule = AttentionPerturbation(mode, threshold=threshold, blocks=(0,))
    p_action, p_attention = forward(s, params, obs, rule)
    if mode == "scale":
        expected = np.where(fired, np.float32(0.1) * block0, block0)
    else:
        row_rest = np.where(fired, 0, block0).sum(-1, keepdims=True) / (~fired).sum(-1, keepdims=True)
        expected = np.where(fired, row_rest, block0)
    if mode == "scale":       # the same float32 product: exact
        np.testing.assert_array_equal(p_attention[0], expected)
    else:                     # a sum in another order: to rounding
        np.testing.assert_allclose(p_attention[0], expected, rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(p_attention[0][~fired], block0[~fired])
    # The action changes in the frame where a weight fired and is bit-identical in the others.
    changed = np.any(p_action != action, axis=-1)
    np.testing.assert_array_equal(changed, frames)


# ---------- the study ----------

def test_offset_keys_continue_the_protocol_seeds():
    keys = protocol.evaluation_keys("open_room", 3, 2)
    np.testing.assert_array_equal(offset_evaluation_keys("open_room", 3, 2, 0), keys)
    np.testing.assert_array_equal(offset_evaluation_keys("open_room", 2, 2, 1), keys[1:])
    assert perturbation_for("none") is None
    assert perturbation_for("top1_scale") == AttentionPerturbation("topk", k=1)
    with pytest.raises(GTRLError):
        perturbation_for("zero")


# perturbation_study and perturbation_boxplot end to end: tests/test_study.py's smoke study
# (its perturbation stage) checks the seeds, the attention statistics, the modes and the figure.
