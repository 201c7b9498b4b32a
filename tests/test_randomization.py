"""Domain randomisation (envs/randomization.py): off by default and then the plain program;
every draw reproducible from its key and inside its ranges; HSV against colorsys; identity
ranges render the plain frame; frame drops, latency and speed factors do what they say; the
robot is never inside an obstacle; `gtrl render --randomize` writes its grid."""
import colorsys
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make_env, randomization
from envs.env_config import EnvConfig, RandomizationConfig, default_config
from envs.wrappers import AutoReset
from gtrl_common.errors import GTRLError

SMALL = dict(image_width=16, image_height=12)


def test_off_by_default_and_in_the_presets():
    from train import train_config as tc
    assert not EnvConfig().randomization.enabled
    for name in tc.PRESETS:
        assert not tc.preset(name).env.randomization.enabled
    env = make_env("lab", **SMALL)
    assert env.draw_randomization(jax.random.key(0)) is None     # so reset keeps no "dr"
    assert randomization.training_ranges().enabled and randomization.held_out_ranges().enabled
    with pytest.raises(GTRLError, match="must be a RandomizationConfig"):
        EnvConfig(randomization={"hue": 0.1})   # a dict goes through default_config/replace


@pytest.mark.parametrize("field, value, message", [
    ("gamma", (1.2, 0.8), "low <= high"), ("v_scale", (0.9,), "range"),
    ("blur_p", 1.5, "probability"), ("hue", 0.7, "half the colour circle"),
    ("camera_height", 0.48, "above the floor"), ("fov_scale", (1.0, 1.7), "< 360"),
    ("camera_pitch_deg", 50.0, "45 degrees"), ("light_deg", math.nan, "finite")])
def test_bad_ranges_are_one_clear_error(field, value, message):
    """Each is refused naming the field as the flags spell it (EnvConfig.randomization.NAME),
    whether set through EnvConfig's overrides or on a RandomizationConfig of its own (the
    checks that need the camera, height and field of view, only once it is in an EnvConfig)."""
    with pytest.raises(GTRLError, match=message) as e:
        default_config(**{f"randomization.{field}": value})
    assert f"randomization.{field}" in str(e.value)
    if field not in ("camera_height", "fov_scale"):
        with pytest.raises(GTRLError, match=message):
            RandomizationConfig(**{field: value})


def test_hsv_matches_colorsys():
    rng = np.random.default_rng(0)
    rgb = np.concatenate([rng.uniform(0, 1, (200, 3)), np.eye(3), [[0.5, 0.5, 0.5], [0, 0, 0]]])
    h, s, v = (np.asarray(x) for x in randomization.rgb_to_hsv(jnp.asarray(rgb, jnp.float32)))
    ref = np.array([colorsys.rgb_to_hsv(*c) for c in rgb])
    np.testing.assert_allclose(np.stack([h, s, v], 1), ref, atol=1e-5)
    back = np.asarray(randomization.hsv_to_rgb(*(jnp.asarray(ref[:, i], jnp.float32) for i in range(3))))
    np.testing.assert_allclose(back, np.array([colorsys.hsv_to_rgb(*c) for c in ref]), atol=1e-5)
    np.testing.assert_allclose(back, rgb, atol=1e-5)


def test_every_draw_is_reproducible_and_inside_its_ranges():
    cfg = EnvConfig(randomization=randomization.training_ranges())
    r = cfg.randomization
    env = make_env("lab", cfg)
    tables = env.renderer.tables
    draw = jax.jit(jax.vmap(lambda k: randomization.draw(k, cfg, tables)))
    keys = jax.random.split(jax.random.key(5), 512)
    a, b = draw(keys), draw(keys)
    for name in a:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]))
    other = draw(jax.random.split(jax.random.key(6), 512))
    assert not np.array_equal(np.asarray(a["gamma"]), np.asarray(other["gamma"]))
    d = {k: np.asarray(v, np.float64) for k, v in a.items()}

    def within(x, lo, hi):
        assert x.min() >= lo - 1e-6 and x.max() <= hi + 1e-6, (x.min(), x.max(), lo, hi)
        assert x.max() - x.min() > 0.5 * (hi - lo)     # the draws cover the range

    from envs import shading
    within(d["diffuse"] / shading.DIFFUSE, *r.light_intensity)
    within(d["ambient"] / shading.AMBIENT, *r.ambient)
    within(d["gamma"], *r.gamma)
    within(d["floor_tile"] / tables.floor_tile, *r.floor_tile)
    within(d["camera_height"], cfg.camera_height - r.camera_height,
           cfg.camera_height + r.camera_height)
    for name, deg in (("camera_pitch", r.camera_pitch_deg), ("camera_yaw", r.camera_yaw_deg)):
        within(d[name], -math.radians(deg), math.radians(deg))
    within(d["fov_scale"], *r.fov_scale)
    within(d["noise_scale"], *r.noise_scale)
    within(d["v_scale"], *r.v_scale)
    within(d["omega_scale"], *r.omega_scale)
    assert abs(d["blur"].mean() - r.blur_p) < 0.06 and set(np.unique(d["blur"])) <= {0.0, 1.0}
    np.testing.assert_allclose(np.linalg.norm(d["light_dir"], axis=1), 1.0, atol=1e-5)
    az0 = math.atan2(shading.LIGHT_DIR[1], shading.LIGHT_DIR[0])
    az = np.arctan2(d["light_dir"][:, 1], d["light_dir"][:, 0])
    within(az, az0 - math.radians(r.light_deg), az0 + math.radians(r.light_deg))
    assert (d["light_dir"][:, 2] >= math.sin(math.radians(10)) - 1e-6).all()
    # colours: in [0, 1]; the hue of every saturated primitive moved by at most r.hue
    rgb = d["geom_rgb"]
    assert rgb.min() >= 0 and rgb.max() <= 1 and d["floor_rgb"].min() >= 0
    np.testing.assert_array_equal(rgb[:, 0], np.broadcast_to(tables.geoms[0, 9:12], rgb[:, 0].shape))
    base = tables.geoms[1:, 9:12]
    for g in np.flatnonzero(np.ptp(base, axis=1) > 0.1)[:5]:
        h0 = colorsys.rgb_to_hsv(*base[g])[0]
        h = np.array([colorsys.rgb_to_hsv(*c)[0] for c in rgb[:, g + 1]])
        shift = (h - h0 + 0.5) % 1.0 - 0.5
        assert np.abs(shift).max() <= r.hue + 1e-4 and np.abs(shift).max() > 0.5 * r.hue


def test_identity_ranges_render_the_plain_frame():
    """A randomised env whose draws are all identities (only a zero-effect coin is on) renders
    what the plain env renders: the randomised path is the plain one plus its factors."""
    plain = make_env("lab", image_width=32, image_height=24)
    same = make_env("lab", image_width=32, image_height=24, **{"randomization.latency_p": 1e-12})
    assert same.config.randomization.enabled
    key, pose, goal = jax.random.key(2), jnp.array([-5.0, -2.3, 0.4]), jnp.array([3.0, 3.0])
    a = np.asarray(jax.jit(plain.reset_to)(key, pose, goal).obs["image"], np.int32)
    b = np.asarray(jax.jit(same.reset_to)(key, pose, goal).obs["image"], np.int32)
    assert np.abs(a - b).max() <= 1 and (a != b).mean() < 0.01   # float32 rays vs float64 ones


def _rollout(env, key, actions, pose=None, goal=None):
    step = jax.jit(env.step)
    state = (jax.jit(env.reset)(key) if pose is None else
             jax.jit(env.reset_to)(key, jnp.asarray(pose), jnp.asarray(goal)))
    states = [state]
    for a in actions:
        states.append(step(states[-1], jnp.asarray(a, jnp.float32)))
    return states


@pytest.mark.slow                        # three env programs (~35 s)
def test_frame_drops_latency_and_speed_factors():
    pose, goal = [-4.0, -2.3, 0.0], [4.0, -2.3]
    # every frame dropped: the newest frame never changes after the first
    env = make_env("lab", **SMALL, randomization=RandomizationConfig(frame_drop_p=1.0))
    s = _rollout(env, jax.random.key(0), [[1.0, 0.0]] * 3, pose, goal)
    first = np.asarray(s[0].obs["image"][..., -3:])
    for st in s[1:]:
        np.testing.assert_array_equal(np.asarray(st.obs["image"][..., -3:]), first)
    # every command one step late: the first step applies "at rest", the next the first command
    env = make_env("lab", **SMALL, randomization=RandomizationConfig(latency_p=1.0))
    s = _rollout(env, jax.random.key(0), [[1.0, 0.0], [-1.0, 0.0]], pose, goal)
    x = [float(st.info["pose"][0]) for st in s]
    assert x[1] == pytest.approx(x[0], abs=1e-6)
    assert x[2] - x[1] == pytest.approx(env.config.v_max * env.config.dt, rel=0.02)
    # half the speed, exactly
    env = make_env("lab", **SMALL, randomization={"v_scale": (0.5, 0.5)})
    s = _rollout(env, jax.random.key(0), [[0.0, 0.0]], pose, goal)
    assert float(s[1].info["pose"][0] - s[0].info["pose"][0]) == pytest.approx(0.25 * 0.2, rel=1e-3)


@pytest.mark.slow                        # 400 randomised steps of 8 envs
def test_randomised_robot_is_never_inside_an_obstacle_and_episodes_redraw():
    env = make_env("lab", **SMALL, randomization=randomization.held_out_ranges(), max_steps=40)
    auto = AutoReset(env)
    n = 8
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(4), n))

    @jax.jit
    def run(state, key):
        def body(st, k):
            a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0).at[:, 0].add(0.8)
            st = jax.vmap(auto.step)(st, jnp.clip(a, -1, 1))
            return st, (st.info["pose"], st.info["dr"]["gamma"], st.done)
        return jax.lax.scan(body, state, jax.random.split(key, 400))

    _, (poses, gamma, done) = run(state, jax.random.key(9))
    poses, gamma, done = np.asarray(poses), np.asarray(gamma), np.asarray(done)
    clear = np.asarray(env.clearance(jnp.asarray(poses.reshape(-1, 3))))
    assert clear.min() >= env.config.collision_margin - 1e-5
    assert done.sum() > n                                  # episodes ended and restarted ...
    changed = (gamma[1:] != gamma[:-1])
    assert changed.any() and not changed[~(done[1:] > 0)].any()   # ... and only they redrew


@pytest.mark.slow                        # a render compile through the CLI (~13 s)
def test_render_randomize_writes_a_grid(tmp_path):
    from cli import main as cli
    out = tmp_path / "dr.png"
    assert cli.main(["render", "--randomize", "--same-pose", "--count", "2", "--width", "16",
                     "--height", "12", "--out", str(out), "--no-map"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_train_randomize_flag_resolves_the_ranges(tmp_path, capsys):
    import json

    from cli import main as cli
    assert cli.main(["train", "--preset", "smoke", "--out", str(tmp_path / "r"), "--randomize",
                     "--env.randomization.hue", "0.15", "--print-config"]) == 0
    env = json.loads(capsys.readouterr().out)["env"]
    ranges = randomization.training_ranges()
    assert env["randomization"]["hue"] == 0.15 and tuple(env["randomization"]["gamma"]) == ranges.gamma
    assert not (tmp_path / "r").exists()
    with pytest.raises(GTRLError, match="unknown randomisation"):
        randomization.ranges("wild")
    off = default_config(**randomization.ranges("off"))
    assert not off.randomization.enabled and off == EnvConfig()


def test_removal_draws_spare_the_walls():
    cfg = EnvConfig(randomization=RandomizationConfig(remove_p=0.3))
    env = make_env("lab", cfg)
    draw = jax.jit(jax.vmap(lambda k: env.draw_randomization(k)))
    present = np.asarray(draw(jax.random.split(jax.random.key(1), 400))["present"])
    walls = [0] + [1 + i for i, b in enumerate(env.world.boxes) if b.name.startswith("wall")]
    assert (present[:, walls] == 1).all()
    others = np.setdiff1d(np.arange(present.shape[1]), walls)
    assert abs(1 - present[:, others].mean() - 0.3) < 0.02
    assert "present" not in make_env("lab", **SMALL, **{"randomization.hue": 0.1}).draw_randomization(
        jax.random.key(0))


@pytest.mark.slow                        # two env programs (~20 s)
def test_removed_furniture_is_neither_seen_nor_felt():
    """Driving north at the island bench: the plain lab stops it (a collision); with every
    piece of furniture removed the robot drives on and no ray hits any of it."""
    pose, goal = jnp.array([-2.5, -2.6, math.pi / 2]), jnp.array([-2.5, 3.5])
    out = {}
    for p in (0.0, 1.0):
        env = make_env("lab", image_width=32, image_height=24,
                       randomization=RandomizationConfig(remove_p=p, latency_p=1e-12))
        state, step = jax.jit(env.reset_to)(jax.random.key(0), pose, goal), jax.jit(env.step)
        hits = 0
        for _ in range(15):
            state = step(state, jnp.array([1.0, 0.0]))
            hits += float(state.info["collision"])
        out[p] = (hits, float(state.info["pose"][1]))
        look = state.info["dr"]
        _, gid, _, _ = jax.jit(lambda q, lk: env.renderer.cast(q, None, lk))(state.info["pose"], look)
        seen = set(np.unique(np.asarray(gid)).tolist())
        furniture = {1 + i for i, b in enumerate(env.world.boxes) if not b.name.startswith("wall")}
        assert (seen & furniture) if p == 0 else not (seen & furniture)
    assert out[0.0][0] > 0 and out[1.0] == (0.0, pytest.approx(-2.6 + 15 * 0.2, abs=1e-3))


# ---- the nested group (EnvConfig.randomization) draws what the flat dr_* fields drew:
# numbers of the env with the 19 flat `dr_*` fields for the same config, seed and actions.
_PINNED_OVERRIDES = {**randomization.ranges("held-out"), "randomization.remove_p": 0.2,
                     "randomization.frame_drop_p": 0.5, "randomization.latency_p": 0.5}
_PINNED_DRAW = {"gamma": 1.0968886613845825, "diffuse": 0.6827112436294556,
                "ambient": 0.69461590051651, "floor_tile": 0.4989047050476074,
                "camera_height": 0.4536397457122803, "camera_pitch": -0.02689332515001297,
                "camera_yaw": -0.06869912147521973, "fov_scale": 0.9391728639602661,
                "noise_scale": 0.33932754397392273, "blur": 0.0, "v_scale": 0.9982091784477234,
                "omega_scale": 1.0191413164138794,
                "light_dir": [-0.0661657378077507, 0.7646676301956177, 0.6410191059112549]}
_PINNED_REMOVED = [5, 6, 10, 11, 13, 14, 16, 20, 23, 25, 28, 29, 33, 36, 37]


def test_a_draw_equals_the_one_of_the_flat_fields():
    env = make_env("lab", **SMALL, **_PINNED_OVERRIDES)
    key = jax.random.split(jax.random.key(7))[0]           # what reset(key(7)) draws with
    dr = {k: np.asarray(v) for k, v in jax.jit(env.draw_randomization)(key).items()}
    for name, value in _PINNED_DRAW.items():
        np.testing.assert_allclose(dr[name], value, rtol=1e-6, atol=1e-7, err_msg=name)
    assert np.flatnonzero(dr["present"] == 0).tolist() == _PINNED_REMOVED


@pytest.mark.slow                        # a randomised reset and step program (~25 s)
def test_a_randomised_reset_and_steps_equal_those_of_the_flat_fields():
    """Images (to a few grey levels in all: float32 rays on another CPU may round a pixel the
    other way), poses and rewards of a reset and two steps, with frame drops and latency on."""
    env = make_env("lab", **SMALL, **_PINNED_OVERRIDES)
    s = _rollout(env, jax.random.key(7), [[0.3, -0.5], [1.0, 0.2]])
    np.testing.assert_allclose([int(np.asarray(st.obs["image"], np.int64).sum()) for st in s],
                               [274592, 273124, 273291], atol=20)
    np.testing.assert_allclose([np.asarray(st.info["pose"]) for st in s[1:]],
                               [[2.7290546894073486, -1.3812651634216309, 1.2705726623535156],
                                [2.7747535705566406, -1.259949803352356, 1.1104865074157715]],
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([float(st.reward) for st in s[1:]],
                               [0.3282328248023987, -0.12338918447494507], rtol=1e-4, atol=1e-5)


# ---- folders written with the flat dr_* fields still load
_OLD_FLAT_ENV = {   # the 19 fields as a config.json of that version held them (JSON lists)
    "dr_light_deg": 40.0, "dr_light_intensity": [0.6, 1.4], "dr_ambient": [0.7, 1.3],
    "dr_gamma": [0.8, 1.25], "dr_hue": 0.08, "dr_saturation": [0.6, 1.4],
    "dr_value": [0.7, 1.3], "dr_floor_tile": [0.7, 1.4], "dr_camera_height": 0.03,
    "dr_camera_pitch_deg": 3.0, "dr_camera_yaw_deg": 3.0, "dr_fov_scale": [0.95, 1.05],
    "dr_noise_scale": [0.5, 2.0], "dr_blur_p": 0.2, "dr_frame_drop_p": 0.03, "dr_remove_p": 0.15,
    "dr_v_scale": [0.9, 1.1], "dr_omega_scale": [0.9, 1.1], "dr_latency_p": 0.05}


def _old_style(cfg) -> dict:
    """cfg's config.json as the version with flat dr_* fields wrote it."""
    import json
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["env"].pop("randomization") is not None
    d["env"].update(_OLD_FLAT_ENV)
    return d


def test_an_old_run_folder_config_loads_into_the_group(tmp_path):
    import json

    from train import run as run_lib
    from train import train_config as tc
    want = tc.build(tc.preset("smoke"), env={**randomization.ranges("training"),
                                             "randomization.remove_p": 0.15})
    old = _old_style(want)
    assert "randomization" not in old["env"] and old["env"]["dr_gamma"] == [0.8, 1.25]
    assert tc.from_dict(old) == want                            # config.json, checkpoint meta
    assert run_lib.checkpoint_config_diffs(old, want) == []     # so its checkpoint resumes
    assert run_lib.checkpoint_config_diffs(old, tc.build(want, env={"randomization.hue": 0.1})) \
        == ["env.randomization.hue: checkpoint 0.08 vs now 0.1"]
    (tmp_path / "config.json").write_text(json.dumps({**old, "_preset": "smoke"}))
    assert run_lib.resumed_config(tmp_path, "smoke", {"total_steps": 400}, {}, {}) == \
        tc.build(want, {"total_steps": 400})
    with pytest.raises(GTRLError, match="does not match this version"):
        tc.from_dict({**old, "env": {**old["env"], "dr_wobble": 1.0}})   # unknown stays refused


def test_an_old_dataset_manifest_and_study_folder_load(tmp_path):
    import json
    import types

    from eval.study.core import Study
    from eval.study.scales import scale
    from train import pretrain as pt
    from train import train_config as tc
    old = _old_style(tc.preset("smoke"))["env"]
    demos = types.SimpleNamespace(manifest={"env": old})
    assert pt.env_config_of(demos).randomization == RandomizationConfig(
        **{k[3:]: tuple(v) if isinstance(v, list) else v for k, v in _OLD_FLAT_ENV.items()})
    # a study folder made with `--set env.dr_hue=0.1` reopens with env.randomization.hue=0.1
    study = Study(tmp_path / "s", scale("smoke", {"env.randomization.hue": 0.1}))
    assert study.base_config().env.randomization.hue == 0.1
    study.open()
    path = tmp_path / "s" / "study.json"
    saved = json.loads(path.read_text())
    env = saved["sizes"]["env"]
    env["dr_hue"] = env.pop("randomization.hue")
    path.write_text(json.dumps(saved))
    study.open()                                                 # the same study: no error
    with pytest.raises(GTRLError, match="holds another study"):
        Study(tmp_path / "s", scale("smoke", {"env.randomization.hue": 0.2})).open()


def test_a_policy_file_exported_before_the_group_still_loads():
    """The shipped example (exported with the flat fields) loads for evaluation: its metadata
    fixes the camera and the action mapping, the randomisation stays off."""
    import pathlib

    from eval.evaluate import policy_file_env
    from train.policies import load_imitation_policy
    path = pathlib.Path(__file__).resolve().parents[1] / "examples/policies/gtrl_lab_demo.npz"
    _, _, model_cfg, meta = load_imitation_policy(path)
    env_cfg = policy_file_env(meta, EnvConfig())
    assert (env_cfg.image_width, env_cfg.image_height, model_cfg.encoder) == (32, 24, "got")
    assert env_cfg.randomization == RandomizationConfig()
    held_out = policy_file_env(meta, default_config(**randomization.ranges("held-out")))
    assert held_out.randomization == randomization.held_out_ranges()
