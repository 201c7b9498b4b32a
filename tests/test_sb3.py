"""envs.sb3: the SB3 VecEnv over NavVectorEnv (against SB3's DummyVecEnv of NavGymEnvs), the
small-camera limit of SB3's default extractor and SmallImageExtractor, and SAC training through it."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is the `sb3` extra: pip install -e '.[sb3]'")

import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.callbacks import EvalCallback  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecTransposeImage  # noqa: E402

import envs.gym as gym_adapter  # noqa: E402
from envs.gym import NavGymEnv, SmallImageWarning  # noqa: E402
from envs.sb3 import NavSB3VecEnv, SmallImageExtractor  # noqa: E402
from gtrl_common.errors import GTRLError  # noqa: E402

pytestmark = pytest.mark.slow   # end-to-end: `pytest -m "not slow"` skips it

# as tests/test_gym.py: small and cheap (SB3's default extractor can't take 16x12: warnings ignored)
KW = dict(world="open_room", image_width=16, image_height=12, max_episode_steps=5, physics_substeps=1,
          reset_candidates=4, goal_min_distance=1.0, goal_max_distance=5.0)
STAND, FORWARD = np.array([-1.0, 0.0], np.float32), np.array([1.0, 0.0], np.float32)
# env 0 reaches its goal, env 1 drives into the east wall (inner face x = 3), env 2 times out
EPISODES = [{"pose": (0.0, 0.0, 0.0), "goal": (0.8, 0.0)}, {"pose": (2.4, 0.0, 0.0), "goal": (-2.0, 0.0)},
            {"pose": (0.0, 0.0, 0.0), "goal": (2.0, 0.0)}]
ACTIONS = np.stack([FORWARD, FORWARD, STAND])


@pytest.fixture(autouse=True)
def _few_threads():
    torch.set_num_threads(1)          # the suite runs one test file per core


@pytest.mark.filterwarnings("ignore::envs.gym.SmallImageWarning")
def test_vec_env_matches_dummy_vec_env_of_single_envs():
    """Step for step what SB3's DummyVecEnv of NavGymEnvs gives, up to each env's first episode
    end (afterwards the new episodes differ: DummyVecEnv draws them from each env's np_random,
    NavVectorEnv from its jax key): obs, rewards, dones, terminal_observation, TimeLimit.truncated,
    is_success, and the per-env info of the ended episode."""
    ours = NavSB3VecEnv(3, **KW)
    ref = DummyVecEnv([lambda: NavGymEnv(**KW) for _ in range(3)])
    for venv in (ours, ref):
        venv.seed(7)
        venv.set_options(EPISODES)
    obs, obs_ref = ours.reset(), ref.reset()
    for k in ("image", "goal"):
        np.testing.assert_array_equal(obs[k], obs_ref[k])
    np.testing.assert_array_equal([i["pose"] for i in ours.reset_infos], [i["pose"] for i in ref.reset_infos])
    ended_at = {}
    for t in range(1, KW["max_episode_steps"] + 1):
        obs, rew, dones, infos = ours.step(ACTIONS)
        obs_ref, rew_ref, dones_ref, infos_ref = ref.step(ACTIONS)
        assert rew.dtype == np.float32 and dones.dtype == np.bool_ and len(infos) == 3
        for i in range(3):
            if i in ended_at:
                continue
            np.testing.assert_array_equal(dones[i], dones_ref[i])
            assert rew[i] == pytest.approx(rew_ref[i], abs=1e-4)
            mine, theirs = infos[i], infos_ref[i]
            assert mine["TimeLimit.truncated"] is theirs["TimeLimit.truncated"]
            for k in ("steps", "success", "is_success", "collision"):
                assert mine[k] == theirs[k], (t, i, k)
            for k in ("pose", "goal_xy", "distance", "r_h", "r_a", "r_g", "r_c", "r_s"):
                np.testing.assert_allclose(mine[k], theirs[k], atol=1e-4, err_msg=f"{t} {i} {k}")
            if dones[i]:
                ended_at[i] = t
                for k in ("image", "goal"):
                    np.testing.assert_array_equal(mine["terminal_observation"][k], theirs["terminal_observation"][k])
                # the returned obs is the new episode's first: its frame repeated through the stack
                image = obs["image"][i]
                for f in range(1, 4):
                    np.testing.assert_array_equal(image[..., 3 * f:3 * f + 3], image[..., :3])
                assert ours.reset_infos[i]["steps"] == 0
            else:
                assert "terminal_observation" not in mine
                for k in ("image", "goal"):
                    np.testing.assert_array_equal(obs[k][i], obs_ref[k][i])
    # every env ended once: the goal and the wall within a few steps, the time-out at the last
    assert ended_at[2] == KW["max_episode_steps"] and max(ended_at[0], ended_at[1]) < ended_at[2]
    # set_attr/env_method: only what one batched env can do, refused with what to do instead
    assert ours.get_attr("render_mode") == [None] * 3 and ours.env_is_wrapped(VecMonitor) == [False] * 3
    with pytest.raises(GTRLError, match="vector_env"):
        ours.env_method("render")
    with pytest.raises(GTRLError, match="all of them"):
        ours.set_attr("final_obs", True, indices=[0])
    ours.close()


@pytest.mark.filterwarnings("ignore::envs.gym.SmallImageWarning")
def test_episode_outcomes_through_sb3_infos():
    """success -> is_success True; collision -> done, not a time-out; time-out -> TimeLimit.truncated."""
    venv = NavSB3VecEnv(3, **KW)
    venv.set_options(EPISODES)
    venv.reset()
    outcome = {}
    for _ in range(KW["max_episode_steps"]):
        _, _, dones, infos = venv.step(ACTIONS)
        for i in np.flatnonzero(dones):
            outcome.setdefault(int(i), (infos[i]["is_success"], infos[i]["collision"],
                                        infos[i]["TimeLimit.truncated"]))
    assert outcome == {0: (True, False, False), 1: (False, True, False), 2: (False, False, True)}


def test_small_camera_warns_and_small_image_extractor_takes_it(monkeypatch):
    """32x24 breaks SB3's default extractor (the warning says so, once); SmallImageExtractor works."""
    monkeypatch.setattr(gym_adapter, "_WARNED_SHAPES", set())
    small = {**KW, "image_width": 32, "image_height": 24}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        venv = NavSB3VecEnv(2, **small)
        NavSB3VecEnv(2, **small)
    assert [w.category for w in caught] == [SmallImageWarning] and "32x24" in str(caught[0].message)
    assert caught[0].filename == __file__
    with pytest.raises(RuntimeError, match="[Kk]ernel size"):          # what the warning foretells
        SAC("MultiInputPolicy", venv, buffer_size=10)
    model = SAC("MultiInputPolicy", venv, buffer_size=10,
                policy_kwargs=dict(features_extractor_class=SmallImageExtractor, net_arch=[16]))
    obs = {k: np.stack([space.sample() for _ in range(2)]) for k, space in venv.observation_space.spaces.items()}
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2, 2) and np.isfinite(action).all() and (np.abs(action) <= 1).all()
    with warnings.catch_warnings(record=True) as caught:                # 64x48: fine, no warning
        warnings.simplefilter("always")
        NavSB3VecEnv(2, **{**KW, "image_width": 64, "image_height": 48})
    assert caught == []


def test_sac_trains_through_sb3(tmp_path):
    """A few hundred SAC steps on NavSB3VecEnv with SB3's default MultiInputPolicy (36x36 camera):
    the logger's success rate and EvalCallback's successes come from info["is_success"], and the
    replay buffer marks time-outs (TimeLimit.truncated) for bootstrapping."""
    cam = {**KW, "image_width": 36, "image_height": 36, "max_episode_steps": 15, "goal_max_distance": 2.5}
    venv = VecMonitor(NavSB3VecEnv(4, **cam))
    eval_env = VecTransposeImage(VecMonitor(NavSB3VecEnv(2, **cam)))   # as SB3 wraps the training env
    callback = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=50, log_path=str(tmp_path), verbose=0)
    model = SAC("MultiInputPolicy", venv, buffer_size=1_000, learning_starts=100, batch_size=32, seed=0,
                policy_kwargs=dict(net_arch=[32, 32]), verbose=0)
    model.learn(300, callback=callback)
    assert model.num_timesteps >= 300
    assert len(model.ep_success_buffer) > 0 and len(model.ep_info_buffer) > 0
    assert set(model.ep_success_buffer) <= {0.0, 1.0, True, False}
    assert len(callback.evaluations_successes) >= 1 and len(callback.evaluations_successes[0]) == 2
    n = model.replay_buffer.size() if not model.replay_buffer.full else model.replay_buffer.buffer_size
    timeouts = model.replay_buffer.timeouts[:n]
    assert (timeouts > 0).any() and (model.replay_buffer.dones[:n][timeouts > 0] == 1).all()
    assert np.isfinite(model.policy.actor.mu.weight.detach().numpy()).all()
