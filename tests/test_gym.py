"""envs.gym: the Gymnasium Env / VectorEnv adapters (check_env, seeding, flags, render, autoreset)."""
from __future__ import annotations

import sys
import types
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.error import ResetNeeded  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from gymnasium.wrappers.vector import RecordEpisodeStatistics  # noqa: E402

import envs.gym as gym_adapter  # noqa: E402
from envs import EnvConfig  # noqa: E402
from envs.gym import ENV_ID, NavGymEnv, NavVectorEnv, SmallImageWarning, _newest_frame  # noqa: E402
from gtrl_common.errors import GTRLError  # noqa: E402

# end-to-end: `pytest -m "not slow"` skips it; the 16x12 camera is too small for SB3 (warned where
# SB3 is imported, e.g. by tests/test_sb3.py in the same process; tested below)
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::envs.gym.SmallImageWarning")]

# Small and cheap to compile: 16x12 camera, one physics substep, few reset candidates, near goals
# (the 6 x 6 m open room, inner wall faces at x, y = +-3, pillars at (-1.6, 1.6), (1.6, -1.6)).
KW = dict(world="open_room", image_width=16, image_height=12, max_steps=20, physics_substeps=1,
          reset_candidates=4, goal_min_distance=1.0, goal_max_distance=5.0)
STAND, FORWARD, TURN = np.array([-1.0, 0.0], np.float32), np.array([1.0, 0.0], np.float32), \
    np.array([-1.0, 0.5], np.float32)   # v = 0; full speed ahead; turn in place (v = 0)
N = 4
NO_LIMIT = {k: v for k, v in KW.items() if k != "max_steps"}   # for gymnasium.make / make_vec


@pytest.fixture(scope="module")
def env():
    e = NavGymEnv(render_mode="rgb_array", **KW)
    yield e
    e.close()


def rollout(env, actions, **reset_kwargs):
    """(obs list, rewards, terminated, truncated, infos) of reset + len(actions) steps."""
    obs, info = env.reset(**reset_kwargs)
    out = [[obs], [], [], [], [info]]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        for lst, v in zip(out, (obs, r, term, trunc, info)):
            lst.append(v)
        if term or trunc:
            break
    return out


# ----------------------------------------------------------------------------- single env

def test_check_env_passes_without_warnings(env):
    # through gymnasium.make so the env has a spec: check_env then also re-creates it with every
    # declared render mode and checks close(); the compiled functions are shared, so that is cheap
    made = gymnasium.make(ENV_ID, render_mode="rgb_array", max_episode_steps=KW["max_steps"], **NO_LIMIT)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(made.unwrapped)
    assert [str(w.message) for w in caught] == []
    # one compilation per (world, config)
    assert gymnasium.make(ENV_ID, **NO_LIMIT).unwrapped._fns is made.unwrapped._fns
    assert NavGymEnv(max_episode_steps=KW["max_steps"], **NO_LIMIT)._fns is env._fns
    assert env.metadata["render_fps"] == 5 and env.metadata["render_modes"] == ["rgb_array"]
    assert env.action_space == gymnasium.spaces.Box(-1, 1, (2,), np.float32)
    image, goal = env.observation_space["image"], env.observation_space["goal"]
    assert image.shape == (12, 16, 12) and image.dtype == np.uint8 and (image.high == 255).all()
    np.testing.assert_array_equal(goal.low, [0, -1])
    np.testing.assert_array_equal(goal.high, [1, 1])


def test_seeding_reproduces_episodes(env):
    actions = [FORWARD, np.array([0.3, -0.7], np.float32), TURN, FORWARD, STAND]
    a = rollout(env, actions, seed=3)
    b = rollout(env, actions, seed=3)
    for x, y in zip(a[0], b[0]):                     # identical observations, step by step
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["goal"], y["goal"])
    assert a[1] == b[1] and a[2] == b[2] and a[3] == b[3]
    for x, y in zip(a[4], b[4]):
        np.testing.assert_array_equal(x["pose"], y["pose"])
        assert x["r_h"] == y["r_h"] and x["distance"] == y["distance"]
    other = env.reset(seed=4)[1]
    assert not np.allclose(other["pose"], a[4][0]["pose"])       # another seed, another start
    # the constructor's seed makes the first unseeded reset reproducible (it shares the compile)
    seeded = NavGymEnv(seed=3, **KW)
    np.testing.assert_array_equal(seeded.reset()[0]["image"], a[0][0]["image"])
    # an unseeded reset after a seeded one continues the seeded generator deterministically
    env.reset(seed=3)
    next_a = env.reset()[1]["pose"]
    env.reset(seed=3)
    np.testing.assert_array_equal(env.reset()[1]["pose"], next_a)


def test_types_of_step_outputs(env):
    obs, info = env.reset(seed=0)
    obs2, r, term, trunc, info = env.step(TURN)
    assert obs2["image"].dtype == np.uint8 and obs2["goal"].dtype == np.float32
    assert obs2["image"].flags.writeable and obs2 in env.observation_space
    assert type(r) is float and type(term) is bool and type(trunc) is bool
    assert set(info) >= {"pose", "goal_xy", "distance", "success", "collision", "steps",
                         "r_h", "r_a", "r_g", "r_c", "r_s"}
    assert info["steps"] == 1 and type(info["r_h"]) is float and info["pose"].shape == (3,)
    assert r == pytest.approx(sum(info[k] for k in ("r_h", "r_a", "r_g", "r_c", "r_s")), abs=1e-4)


def test_time_out_is_truncation_not_termination(env):
    obs, rew, term, trunc, infos = rollout(env, [STAND] * 25, seed=0,
                                           options={"pose": (0.0, 0.0, 0.0), "goal": (2.0, 0.0)})
    assert len(rew) == KW["max_steps"]                              # ended at the 20th step
    assert trunc[-1] and not term[-1] and not any(trunc[:-1]) and not any(term)
    assert not infos[-1]["success"] and not infos[-1]["collision"]
    with pytest.raises(ResetNeeded, match="call reset"):
        env.step(STAND)


def test_reaching_the_goal_terminates_with_success(env):
    _, rew, term, trunc, infos = rollout(env, [FORWARD] * 5, seed=0,
                                         options={"pose": (0.0, 0.0, 0.0), "goal": (0.8, 0.0)})
    np.testing.assert_allclose(infos[0]["pose"], [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(infos[0]["goal_xy"], [0.8, 0], atol=1e-6)
    assert term[-1] and not trunc[-1] and len(rew) <= 3
    assert infos[-1]["success"] and not infos[-1]["collision"] and rew[-1] > 100
    # SB3's logger and EvalCallback read the outcome from "is_success"
    assert [i["is_success"] for i in infos] == [i["success"] for i in infos] == [False] * (len(rew)) + [True]


def test_collision_terminates(env):
    # facing the east wall (inner face x = 3): the footprint's front edge starts 0.3 m from it
    _, rew, term, trunc, infos = rollout(env, [FORWARD] * 5, seed=0,
                                         options={"pose": (2.4, 0.0, 0.0), "goal": (-2.0, 0.0)})
    assert term[-1] and not trunc[-1] and len(rew) <= 3
    assert infos[-1]["collision"] and not infos[-1]["success"] and rew[-1] < -90
    assert infos[-1]["pose"][0] + 0.3 < 3.0                             # stopped before the wall


def test_bad_reset_options_and_actions_raise(env):
    with pytest.raises(ValueError, match="both 'pose'"):
        env.reset(options={"pose": (0.0, 0.0, 0.0)})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"pose": (0.0, 0.0, 0.0), "goal": (1.0, 0.0), "yaw": 1.0})
    with pytest.raises(ValueError, match="collision_margin"):        # inside the east wall
        env.reset(options={"pose": (3.0, 0.0, 0.0), "goal": (0.0, 0.0)})
    with pytest.raises(ValueError, match="outside the world bounds"):
        env.reset(options={"pose": (0.0, 0.0, 0.0), "goal": (9.0, 0.0)})
    with pytest.raises(ValueError, match="shape"):
        env.reset(options={"pose": (0.0, 0.0), "goal": (1.0, 0.0)})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ResetNeeded):
        NavGymEnv(**KW).step(STAND)


def test_render_is_the_newest_frame(env):
    obs, _ = env.reset(seed=5)
    obs, *_ = env.step(TURN)
    frame = env.render()
    assert frame.shape == (12, 16, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, obs["image"][..., -3:])
    assert NavGymEnv(**KW).render_mode is None
    with pytest.raises(ValueError, match="render_mode"):
        NavGymEnv(render_mode="human", **KW)
    # grey stacks (channels = 1): the newest frame is repeated to three channels
    grey = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    np.testing.assert_array_equal(_newest_frame(grey, 1), np.repeat(grey[..., -1:], 3, axis=-1))


# ----------------------------------------------------------------------------- vector env

@pytest.fixture(scope="module")
def venv():
    v = NavVectorEnv(N, render_mode="rgb_array", **KW)
    yield v
    v.close()


def test_vector_spaces_and_outputs(venv):
    assert venv.num_envs == N and venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert venv.single_observation_space["image"].shape == (12, 16, 12)
    assert venv.observation_space["image"].shape == (N, 12, 16, 12)
    assert venv.observation_space["goal"].shape == (N, 2)
    assert venv.action_space.shape == (N, 2) and venv.single_action_space.shape == (2,)
    obs, info = venv.reset(seed=0)
    assert obs in venv.observation_space and info["pose"].shape == (N, 3) and info["_pose"].all()
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert obs in venv.observation_space
    assert obs["image"].dtype == np.uint8 and obs["goal"].dtype == np.float32
    assert rew.shape == (N,) and rew.dtype == np.float64
    assert term.dtype == np.bool_ and trunc.dtype == np.bool_ and term.shape == trunc.shape == (N,)
    frames = venv.render()
    assert len(frames) == N and all(f.shape == (12, 16, 3) and f.dtype == np.uint8 for f in frames)
    np.testing.assert_array_equal(frames[1], obs["image"][1, ..., -3:])
    made = gymnasium.make_vec(ENV_ID, num_envs=2, max_episode_steps=KW["max_steps"], **NO_LIMIT)
    assert isinstance(made.unwrapped, NavVectorEnv) and made.num_envs == 2


def test_vector_seeding_matches_single_envs(venv, env):
    """reset(seed=s): env i replays NavGymEnv.reset(seed=s + i), step for step (as SyncVectorEnv)."""
    actions = [TURN, np.array([-1.0, -0.8], np.float32), STAND]
    obs0, info0 = venv.reset(seed=10)
    stepped = [venv.step(np.tile(a, (N, 1))) for a in actions]
    again, _ = venv.reset(seed=10)
    np.testing.assert_array_equal(again["image"], obs0["image"])
    assert len({tuple(p) for p in info0["pose"].round(3)}) == N                 # all different
    for i in (0, N - 1):
        single = rollout(env, actions, seed=10 + i)
        np.testing.assert_array_equal(single[0][0]["image"], obs0["image"][i])
        for t, (obs, rew, *_) in enumerate(stepped):
            np.testing.assert_array_equal(single[0][t + 1]["image"], obs["image"][i])
            assert single[1][t] == pytest.approx(float(rew[i]), abs=1e-5)


def test_vector_autoreset_same_step(venv, env):
    stats = RecordEpisodeStatistics(venv)
    stats.reset(seed=20)
    # env 0 times out one step before the others; all turn in place, so only time-outs end
    st = venv.state
    venv.state = st.replace(info={**st.info, "steps": st.info["steps"].at[0].add(1)})
    old_goals = venv.state.info["goal_xy"]
    action = np.tile(TURN, (N, 1))
    for t in range(KW["max_steps"] - 2):
        _, _, term, trunc, info = stats.step(action)
        assert not (term | trunc).any() and "final_info" not in info
    obs, rew, term, trunc, info = stats.step(action)                    # env 0's 20th step
    np.testing.assert_array_equal(trunc, [True, False, False, False])
    assert not term.any()
    assert info["steps"][0] == 0 and (info["steps"][1:] == KW["max_steps"] - 1).all()
    np.testing.assert_array_equal(info["_final_obs"], trunc)
    assert info["final_obs"][0] is not None and all(o is None for o in info["final_obs"][1:])
    assert info["final_info"]["steps"][0] == KW["max_steps"] and info["_final_info"][0]
    np.testing.assert_array_equal(info["final_info"]["is_success"], info["final_info"]["success"])
    np.testing.assert_array_equal(info["is_success"], info["success"])
    np.testing.assert_array_equal(info["final_info"]["goal_xy"][0], np.asarray(old_goals[0]))
    assert not np.allclose(info["goal_xy"][0], np.asarray(old_goals[0]))     # a new goal
    for k in range(1, 4):                               # the new episode's first obs: frame repeated
        np.testing.assert_array_equal(obs["image"][0, ..., 3 * k:3 * k + 3], obs["image"][0, ..., :3])
    assert info["episode"]["l"][0] == KW["max_steps"] - 1 and info["_episode"][0]
    obs, rew, term, trunc, info = stats.step(action)                    # everyone else's 20th
    np.testing.assert_array_equal(trunc, [False, True, True, True])
    assert info["steps"][0] == 1 and (info["steps"][1:] == 0).all()
    # final_obs is the true last observation: env 1 is untouched, so NavGymEnv(seed=21) shows it
    single = rollout(env, [TURN] * 25, seed=21)
    assert single[3][-1] and len(single[1]) == KW["max_steps"]
    np.testing.assert_array_equal(info["final_obs"][1]["image"], single[0][-1]["image"])
    np.testing.assert_array_equal(info["final_obs"][1]["goal"], single[0][-1]["goal"])
    np.testing.assert_allclose(info["final_info"]["pose"][1], single[4][-1]["pose"], atol=1e-6)
    assert rew[1] == pytest.approx(single[1][-1], abs=1e-5)


# ----------------------------------------------------------------------------- episode length

def test_one_episode_length_setting(env):
    """max_episode_steps is the one episode length: registered in the spec, gymnasium.make's
    TimeLimit alone ends episodes (no second, internal limit), make_vec and the classes take it."""
    default = EnvConfig().max_steps
    assert gymnasium.spec(ENV_ID).max_episode_steps == default
    # longer than the env's own default: only make's TimeLimit ends the episode, at that step
    made = gymnasium.make(ENV_ID, max_episode_steps=default + 5, **NO_LIMIT)
    made.reset(seed=0, options={"pose": (0.0, 0.0, 0.0), "goal": (2.0, 0.0)})
    ends = [t for t in range(1, default + 6) if any(made.step(STAND)[2:4])]
    assert ends == [default + 5]
    assert gymnasium.make(ENV_ID, **NO_LIMIT).spec.max_episode_steps == default
    # the EnvConfig field would disagree with make's TimeLimit: refused, naming the right argument
    with pytest.raises(GTRLError, match="max_episode_steps=20"):
        gymnasium.make(ENV_ID, **KW)
    with pytest.raises(GTRLError, match="max_episode_steps=20"):
        gymnasium.make(ENV_ID, config=EnvConfig(max_steps=20))
    # make_vec passes the spec's (or its argument) to NavVectorEnv, where it is the env's limit
    assert gymnasium.make_vec(ENV_ID, num_envs=2, **NO_LIMIT).unwrapped.env.config.max_steps == default
    made_vec = gymnasium.make_vec(ENV_ID, num_envs=2, max_episode_steps=20, **NO_LIMIT)
    assert made_vec.unwrapped.env.config.max_steps == 20
    with pytest.raises(GTRLError, match="max_episode_steps=20"):
        gymnasium.make_vec(ENV_ID, num_envs=2, **KW)
    # the classes: max_episode_steps is EnvConfig.max_steps (one compilation), disagreeing is refused
    assert NavVectorEnv(2, max_episode_steps=20, **NO_LIMIT).env.config.max_steps == 20
    assert NavGymEnv(max_episode_steps=KW["max_steps"], **KW)._fns is env._fns
    with pytest.raises(GTRLError, match="same setting"):
        NavGymEnv(max_episode_steps=30, **KW)
    with pytest.raises(GTRLError, match=">= 1"):
        NavGymEnv(max_episode_steps=0, **NO_LIMIT)


# ----------------------------------------------------------------------------- SB3's image limits

def test_small_camera_warns_once_where_sb3_is_loaded(monkeypatch):
    monkeypatch.setattr(gym_adapter, "_WARNED_SHAPES", set())
    monkeypatch.delitem(sys.modules, "stable_baselines3", raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        NavGymEnv(**KW)                                    # 16x12, but no SB3: nothing to say
        assert caught == []
        monkeypatch.setitem(sys.modules, "stable_baselines3", types.ModuleType("stable_baselines3"))
        NavGymEnv(**KW)
        NavGymEnv(**KW)                                    # once per camera shape
        NavVectorEnv(2, **KW)
    assert [w.category for w in caught] == [SmallImageWarning]
    message = str(caught[0].message)
    assert "16x12" in message and ">= 36" in message and "SmallImageExtractor" in message
    assert caught[0].filename == __file__                  # points at the user's line
    # the rules, as SB3 applies them: NatureCNN's 36 px, and the channel axis guessed as the smallest
    problems = gym_adapter.sb3_image_problems
    assert problems(EnvConfig(image_width=64, image_height=48)) == []
    assert problems(EnvConfig(image_width=36, image_height=36)) == []
    assert len(problems(EnvConfig(image_width=35, image_height=48))) == 1
    assert len(problems(EnvConfig(image_width=32, image_height=24))) == 1
    assert "channel-first" in problems(EnvConfig(image_width=64, image_height=40, frames=16))[0]
    assert len(problems(EnvConfig(image_width=64, image_height=12))) == 2
