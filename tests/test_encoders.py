"""GoT / ViT / ConvNet encoders: shapes, validation, float64 numpy reference, token layout."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpy_reference as ref
from gtrl_jax.encoders import Conv, Linear, dummy_observation, make_encoder, patchify, sincos_posemb
from gtrl_common.errors import GTRLError
from model_spec import spec

# Tiny models: 12x16 images, 3x4 grid of 4x4 patches, 2 RGB frames, D=8, 2 heads of 4, MLP 16.
TINY = dict(image_height=12, image_width=16, grid=(3, 4), channels=3, frames=2, dim=8, blocks=2,
            heads=2, head_dim=4, mlp_dim=16, goal_embed_dim=4, conv_channels=(4, 8),
            conv_kernel=3, actor_hidden=(16,), critic_hidden=(16, 8))


def rel_err(a, b):
    """max |a - b| / max |b| (elementwise relative error is meaningless near zero)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def random_obs(cfg, batch, seed):
    rng = np.random.default_rng(seed)
    return {"image": jnp.asarray(rng.integers(0, 256, (batch, cfg.image_height, cfg.image_width,
                                                       cfg.in_channels), dtype=np.uint8)),
            "goal": jnp.asarray(rng.uniform(-1, 1, (batch, cfg.goal_dim)).astype(np.float32))}


@functools.cache
def build(kind, seed=0, **overrides):
    """(cfg, encoder, params) of a tiny config, cached across tests. Eager init: compiling
    init is slower than dispatching its few random ops."""
    cfg = spec(**{**TINY, "encoder": kind, **overrides})
    enc = make_encoder(cfg.model, cfg.image_shape)
    params = enc.init(jax.random.PRNGKey(seed), dummy_observation(cfg.model, cfg.image_shape))["params"]
    return cfg, enc, params


@functools.cache
def _jitted_apply(enc):
    # One compilation per (module, input shapes, return_attention): far cheaper than eager
    # op-by-op dispatch for these many small configs.
    return jax.jit(enc.apply, static_argnames="return_attention")


def apply(enc, params, obs, **kw):
    return _jitted_apply(enc)({"params": params}, obs, **kw)


@pytest.fixture(scope="module")
def got():
    return build("got")


# --- shapes and validation -------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["got", "vit"])
@pytest.mark.parametrize("size", [dict(image_height=12, image_width=16, grid=(3, 4)),
                                  dict(image_height=8, image_width=8, grid=(2, 2), channels=1, frames=4),
                                  dict(image_height=6, image_width=20, grid=(1, 5), frames=1)])
def test_transformer_shapes(kind, size):
    cfg, enc, params = build(kind, **size)
    latent, attention = apply(enc, params, random_obs(cfg, 3, 0), return_attention=True)
    assert latent.shape == (3, cfg.latent_dim(kind)) and latent.dtype == jnp.float32
    t = 1 + cfg.grid[0] * cfg.grid[1]
    assert len(attention) == cfg.blocks
    assert all(a.shape == (3, cfg.heads, t, t) for a in attention)
    assert params["patch_embed"]["kernel"].shape == (cfg.patch_dim, cfg.dim)


def test_convnet_shape():
    cfg, enc, params = build("convnet")
    assert apply(enc, params, random_obs(cfg, 2, 0)).shape == (2, 8 + 4)
    assert cfg.conv_feature_size == (2, 3)  # 12x16 -> 5x7 -> 2x3 with k3 s2


@pytest.mark.parametrize("bad", [
    dict(grid=(5, 4)),                      # 12 rows not divisible by 5
    dict(grid=(3, 3)),                      # 16 cols not divisible by 3
    dict(grid=(3,)),                        # not (rows, cols)
    dict(heads=0), dict(heads=-1), dict(head_dim=0), dict(dim=0), dict(blocks=0),
    dict(heads=2.0),                        # not an integer
    dict(encoder="resnet"), dict(critic_layout="both"), dict(vit_pool="max"),
    dict(log_std_min=3.0),
    dict(encoder="convnet", conv_kernel=7),  # 12 -> 3 -> nothing
    dict(critic_layout="separate", critic_encoder="convnet", conv_channels=(4, 4, 4)),
    dict(encoder="vit", vit_posemb="sincos", dim=6),
])
def test_bad_configs_raise_at_construction(bad):
    with pytest.raises(GTRLError):
        cfg = spec(**{**TINY, **bad})
        cfg.model.check_image(cfg.image_shape)     # grid / conv fit: against the env's image


def test_bad_observations_raise_at_call(got):
    cfg, enc, params = got
    obs = random_obs(cfg, 2, 0)
    bad_obs = [
        {"image": obs["image"].astype(jnp.float32) / 255.0, "goal": obs["goal"]},  # normalised
        {"image": obs["image"].astype(jnp.int32), "goal": obs["goal"]},
        {"image": obs["image"][0], "goal": obs["goal"]},                            # no batch axis
        {"image": obs["image"][:, :8], "goal": obs["goal"]},                        # wrong size
        {"image": obs["image"], "goal": obs["goal"][:1]},                           # batch mismatch
        {"image": obs["image"], "goal": obs["goal"].astype(jnp.int32)},
        {"image": obs["image"]},
        (obs["image"], obs["goal"]),
    ]
    for o in bad_obs:
        with pytest.raises(GTRLError):
            enc.apply({"params": params}, o)
        with pytest.raises(GTRLError):
            apply(enc, params, o)  # under jit: raised at trace time
    cfg_c, enc_c, params_c = build("convnet")
    with pytest.raises(GTRLError):
        apply(enc_c, params_c, random_obs(cfg_c, 1, 0), return_attention=True)


# --- the GoT sees both inputs; token layout ----------------------------------------------------

@pytest.mark.parametrize("kind", ["got", "vit", "convnet"])
def test_latent_depends_on_image_and_goal(kind, got):
    cfg, enc, params = build(kind)
    obs = random_obs(cfg, 2, 1)
    base = np.asarray(apply(enc, params, obs))
    other_image = {"image": random_obs(cfg, 2, 2)["image"], "goal": obs["goal"]}
    other_goal = {"image": obs["image"], "goal": obs["goal"] + 0.5}
    for changed in (other_image, other_goal):
        delta = np.abs(np.asarray(apply(enc, params, changed)) - base)
        assert np.all(delta.max(axis=1) > 1e-3), f"{kind} latent ignores an input"


def test_goal_token_index_0_and_row_major_patches(got):
    """In block 0 only token 0 depends on the goal and only token 1 + r*cols + c on patch (r, c):
    perturbing it changes that token's attention row, and leaves every other query's
    weights over the remaining keys unchanged up to normalisation."""
    cfg, enc, params = got
    obs = random_obs(cfg, 1, 3)

    def block0(o):
        return np.asarray(apply(enc, params, o, return_attention=True)[1][0][0], np.float64)

    def untouched(a, b, token):
        keep = [i for i in range(a.shape[-1]) if i != token]
        sub_a, sub_b = a[:, keep][:, :, keep], b[:, keep][:, :, keep]
        sub_a, sub_b = (s / s.sum(-1, keepdims=True) for s in (sub_a, sub_b))
        return np.max(np.abs(sub_a - sub_b))

    base = block0(obs)
    moved = block0({"image": obs["image"], "goal": obs["goal"] + 0.7})
    assert untouched(base, moved, 0) < 1e-5
    assert np.max(np.abs(base[:, 0] - moved[:, 0])) > 1e-3
    ph, pw = cfg.patch_size
    r, c = 1, 2
    image = np.asarray(obs["image"]).copy()
    window = (0, slice(r * ph, (r + 1) * ph), slice(c * pw, (c + 1) * pw))
    image[window] = 255 - image[window]
    moved = block0({"image": jnp.asarray(image), "goal": obs["goal"]})
    token = 1 + r * cfg.grid[1] + c
    assert untouched(base, moved, token) < 1e-5
    assert np.max(np.abs(base[:, token] - moved[:, token])) > 1e-3


def test_patchify_order_matches_reference(got):
    cfg, _, _ = got
    image = random_obs(cfg, 2, 4)["image"]
    np.testing.assert_allclose(patchify(image, cfg.grid), ref.patches(np.asarray(image), cfg), rtol=1e-6)


# --- float64 numpy reference -----------------------------------------------------------------

def _check_against_reference(kind, ref_fn, cfg, enc, params, seed):
    obs = random_obs(cfg, 2, seed)
    latent, attention = apply(enc, params, obs, return_attention=True)
    want_latent, want_attention = ref_fn(params, np.asarray(obs["image"]), np.asarray(obs["goal"]), cfg)
    assert rel_err(latent, want_latent) < 1e-5
    for got_a, want_a in zip(attention, want_attention, strict=True):
        assert rel_err(got_a, want_a) < 1e-5
        np.testing.assert_allclose(np.sum(got_a, axis=-1), 1.0, atol=1e-5)
    # The default output is the same latent (its last block on token 0 alone: the same
    # sums, in another order).
    assert rel_err(apply(enc, params, obs), latent) < 1e-6


def test_got_matches_numpy_reference(got):
    _check_against_reference("got", ref.got, *got, seed=5)


def test_got_matches_numpy_reference_grey_tanh_gelu_3_blocks():
    cfg, enc, params = build("got", seed=1, channels=1, frames=3, blocks=3, heads=3,
                             gelu_exact=False, ln_eps=1e-3)
    _check_against_reference("got", ref.got, cfg, enc, params, seed=6)


@pytest.mark.parametrize("variant", [dict(), dict(vit_pool="mean", vit_posemb="sincos")])
def test_vit_matches_numpy_reference(variant):
    cfg, enc, params = build("vit", **variant)
    _check_against_reference("vit", ref.vit, cfg, enc, params, seed=7)
    if variant:
        assert "cls_token" not in params and "pos_embed" not in params
        np.testing.assert_allclose(sincos_posemb(*cfg.grid, cfg.dim), ref.sincos(*cfg.grid, cfg.dim),
                                   atol=1e-6)


def test_convnet_matches_numpy_reference():
    cfg, enc, params = build("convnet")
    obs = random_obs(cfg, 2, 8)
    want = ref.convnet(params, np.asarray(obs["image"]), np.asarray(obs["goal"]), cfg)
    assert rel_err(apply(enc, params, obs), want) < 1e-5


def test_attention_rows_sum_to_one_on_extreme_inputs(got):
    cfg, enc, params = got
    obs = {"image": jnp.full((1, cfg.image_height, cfg.image_width, cfg.in_channels), 255, jnp.uint8),
           "goal": jnp.full((1, 2), 50.0)}
    _, attention = apply(enc, params, obs, return_attention=True)
    for a in attention:
        assert np.all(np.isfinite(a)) and np.all(np.asarray(a) >= 0)
        np.testing.assert_allclose(np.sum(a, axis=-1), 1.0, atol=1e-5)


# --- init ------------------------------------------------------------------------------------

def test_init_is_seeded_and_reference_style(got):
    cfg, enc, params = got
    again = build.__wrapped__("got")[2]  # uncached: a fresh init with the same key
    jax.tree.map(np.testing.assert_array_equal, params, again)
    other = build("got", seed=1)[2]
    assert not np.array_equal(params["block_0"]["mlp_in"]["kernel"],
                              other["block_0"]["mlp_in"]["kernel"])
    ln = params["block_0"]["ln1"]
    np.testing.assert_array_equal(ln["scale"], 1.0)
    np.testing.assert_array_equal(ln["bias"], 0.0)
    pos = np.asarray(params["pos_embed"])                     # N(0, 1), 104 samples
    assert abs(pos.std() - 1.0) < 0.3 and abs(pos.mean()) < 0.3
    # Linear: Xavier-uniform kernel, U(±1/sqrt(fan_in)) bias; Conv: U(±1/sqrt(fan_in)) both.
    lin = Linear(256).init(jax.random.PRNGKey(0), jnp.zeros((1, 64)))["params"]
    w, b = np.asarray(lin["kernel"]), np.asarray(lin["bias"])
    bound = np.sqrt(6.0 / (64 + 256))
    assert bound * 0.98 < np.abs(w).max() <= bound and abs(w.std() - bound / np.sqrt(3)) < 0.03 * bound
    assert 0.9 / 8 < np.abs(b).max() <= 1 / 8
    conv = Conv(64, 3, 2).init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 16)))["params"]
    fan_in_bound = 1 / np.sqrt(16 * 9)
    for x in (conv["kernel"], conv["bias"]):
        assert 0.9 * fan_in_bound < np.abs(x).max() <= fan_in_bound


# --- the readout-only last block and the im2col convolution ------------------------------------

@pytest.mark.parametrize("kind,blocks", [("got", 1), ("got", 2), ("vit", 2), ("got", 3)])
def test_readout_only_last_block_gives_the_all_token_latent(kind, blocks):
    """The latent (last block on token 0 alone) equals the one of every token through every
    block (the path of the attention maps)."""
    cfg, enc, params = build(kind, blocks=blocks)
    obs = random_obs(cfg, 5, 3)
    latent = apply(enc, params, obs)
    full, attention = apply(enc, params, obs, return_attention=True)
    assert latent.shape == full.shape
    assert rel_err(latent, full) < 1e-6
    assert all(a.shape[-2:] == (cfg.model.tokens(kind),) * 2 for a in attention)


def test_conv_valid_matches_lax_convolution_and_its_gradients():
    from gtrl_jax.encoders import conv_valid
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 17, 23, 3)).astype(np.float32))
    for k, stride in ((3, 1), (5, 3), (4, 4), (2, 2)):
        w = jnp.asarray(rng.normal(size=(k, k, 3, 6)).astype(np.float32))
        lax = lambda x, w: jax.lax.conv_general_dilated(
            x, w, (stride, stride), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        np.testing.assert_allclose(conv_valid(x, w, stride), lax(x, w), rtol=1e-5, atol=1e-5)
        g = jax.grad(lambda x, w: (conv_valid(x, w, stride) ** 2).sum(), (0, 1))(x, w)
        g_ref = jax.grad(lambda x, w: (lax(x, w) ** 2).sum(), (0, 1))(x, w)
        for a, b in zip(g, g_ref):
            assert rel_err(a, b) < 1e-5
