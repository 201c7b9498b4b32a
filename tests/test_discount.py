"""The discount against the reward: envs.reward.horizon_values by a step-by-step sum, and the
warning `gtrl train` prints when roaming outweighs arriving (the reference code's 0.999)."""
import dataclasses

import pytest

from envs.env_config import EnvConfig
from envs.reward import horizon_values
from train import train_config as tc


def _by_steps(cfg, gamma, horizon=200_000):
    """Hand-unrolled: r_a = v_max each step for ever; arriving = (r_a + r_h) per step of
    v_max * dt towards the farthest goal, goal_reward on the step that arrives."""
    on = sum(cfg.v_max * gamma ** t for t in range(horizon))
    dist, t, arrive = cfg.goal_max_distance, 0, 0.0
    while True:
        new = dist - cfg.v_max * cfg.dt
        r = cfg.v_max + cfg.eta_h * (dist - new)
        if new <= cfg.goal_radius + 1e-12:
            arrive += gamma ** t * (r + cfg.goal_reward)
            return on, arrive
        arrive += gamma ** t * r
        dist, t = new, t + 1


@pytest.mark.parametrize("gamma", [0.99, 0.999])
@pytest.mark.parametrize("env", [EnvConfig(), EnvConfig(goal_min_distance=1.0, goal_max_distance=8.0)])
def test_horizon_values_match_a_step_by_step_sum(gamma, env):
    v = horizon_values(env, gamma)
    on, arrive = _by_steps(env, gamma)
    assert v["driving_on"] == pytest.approx(on, rel=1e-9)
    assert v["reaching_goal"] == pytest.approx(arrive, rel=1e-9)


def test_hand_worked_paper_env():
    # 14 m - 0.5 m at 0.2 m a step: 68 steps of 1 + 20 * 0.2 = 5, then +100 on the 68th
    v = horizon_values(EnvConfig(), 0.999)
    assert v["driving_on"] == pytest.approx(1000.0)
    assert v["reaching_goal"] == pytest.approx(5 * (1 - 0.999 ** 68) / 0.001 + 0.999 ** 67 * 100)
    assert v["reaching_goal"] == pytest.approx(422.37, abs=0.01)


def test_reference_discount_warns_and_default_does_not():
    paper = tc.preset("paper")
    assert paper.sac.gamma == 0.99 and tc.objective_warnings(paper) == []
    code = dataclasses.replace(paper, sac=dataclasses.replace(paper.sac, gamma=0.999))
    (warning,) = tc.objective_warnings(code)
    assert "sac.gamma=0.999" in warning and "1000" in warning and "422" in warning
    # a sweep warns for each agent's discount that roams
    swept = dataclasses.replace(paper, seeds=3, sweep=("gamma=0.9,0.99,0.999",))
    assert [w.split(":")[0] for w in tc.objective_warnings(swept)] == ["sac.gamma=0.999"]


def test_every_preset_keeps_the_goal_worth_more():
    for name, cfg in tc.PRESETS.items():
        assert tc.objective_warnings(cfg) == [], name


def test_run_header_prints_the_warning(capsys, tmp_path):
    from train.run import print_run_header
    paper = tc.preset("paper")
    print_run_header(tmp_path, paper, 0, "paper", None)
    assert "warning" not in capsys.readouterr().out
    code = dataclasses.replace(paper, sac=dataclasses.replace(paper.sac, gamma=0.999))
    print_run_header(tmp_path, code, 0, "paper", None)
    assert "gtrl train: warning: sac.gamma=0.999" in capsys.readouterr().out
