"""Evaluation protocol: fixed seeded start/goal sets, per-seed statistics, `gtrl eval` on a run."""
import json
import math

import numpy as np
import pytest

from eval import protocol
from eval.evaluate import evaluate_run


def test_evaluation_keys_fixed_per_world_seed_episode():
    a = protocol.evaluation_keys("lab", 3, 4)
    assert a.shape == (3, 4, 2)
    np.testing.assert_array_equal(a, protocol.evaluation_keys("lab", 3, 4))
    # a prefix of a larger set is the same set (episode e of seed s never depends on the size)
    np.testing.assert_array_equal(a[:2, :3], protocol.evaluation_keys("lab", 2, 3))
    assert not np.array_equal(a, protocol.evaluation_keys("office", 3, 4))
    flat = np.asarray(a).reshape(-1, 2)
    assert len({tuple(k) for k in flat}) == 12
    with pytest.raises(ValueError, match="evaluation seed"):
        protocol.evaluation_keys("lab", 0, 4)


def test_summarise_hand_values():
    # 2 seeds x 4 episodes; outcome 1 = goal, 2 = collision, 3 = time-out
    episodes = {"outcome": np.array([1, 1, 2, 3, 2, 2, 3, 3]),
                "return": np.array([100., 90., -100., 5., -90., -110., 0., 2.]),
                "path_length": np.array([2., 4., 1., 9., 1., 1., 3., 3.]),
                "steps": np.array([10, 20, 5, 30, 4, 4, 30, 30])}
    rows = protocol.summarise(episodes, 2, 4, dt=0.2)
    assert rows[0] == {"seed": 0, "episodes": 4, "success": 0.5, "collision": 0.25,
                       "timeout": 0.25, "return": pytest.approx(23.75), "path_length": 3.0,
                       "time_s": pytest.approx(3.0)}
    assert rows[1]["success"] == 0.0 and math.isnan(rows[1]["path_length"])
    agg = protocol.aggregate(rows)
    assert agg["success"] == {"mean": 0.25, "std": 0.25}
    assert agg["path_length"]["mean"] == 3.0          # seeds without a success are skipped


@pytest.fixture(scope="module")
def run_dir(smoke_run_dir):
    return smoke_run_dir["dir"]              # the session's smoke run (tests/conftest.py)


@pytest.mark.slow
def test_gtrl_eval_on_a_run_is_deterministic_and_uses_the_fixed_set(run_dir, tmp_path):
    res = evaluate_run(run_dir, None, None, 2, 3, "all", tmp_path / "e.json")
    again = evaluate_run(run_dir, None, None, 2, 3, "1", tmp_path / "e1.json")
    assert [r["agent"] for r in res["results"]] == [0, 1]
    for r in res["results"]:
        assert r["unfinished_episodes"] == 0 and len(r["per_seed"]) == 2
        for row in r["per_seed"]:
            assert row["success"] + row["collision"] + row["timeout"] == pytest.approx(1.0)
    assert again["results"][0]["per_seed"] == res["results"][1]["per_seed"]
    saved = json.loads((tmp_path / "e.json").read_text())
    assert saved["agents"][1]["summary"]["success"]["mean"] == pytest.approx(
        res["results"][1]["summary"]["success"]["mean"])
    # Every policy meets the same fixed starts and goals (they depend only on the keys).
    a0, a1 = res["results"]
    assert a0["start_pose"] == a1["start_pose"] and a0["goal_xy"] == a1["goal_xy"]
    assert len({tuple(p) for p in a0["start_pose"]}) == 6
    assert "agent 1 (seed 1)" in res["table"] and "mean" in res["table"]


@pytest.mark.slow
def test_gtrl_video_writes_a_gif_of_evaluation_episodes(run_dir, tmp_path, capsys):
    import imageio.v3 as iio

    from cli import main as cli
    out = tmp_path / "ep.gif"
    assert cli.main(["video", "--run", str(run_dir), "--episodes", "1", "--out", str(out)]) == 0
    frames = iio.imread(out, index=None)
    assert frames.ndim == 4 and frames.shape[0] >= 2 and frames.shape[-1] in (3, 4)
    assert out.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert frames[0].std() > 0 and not (frames[0] == frames[-1]).all()
    for argv, message in [(["--out", str(tmp_path / "x.avi")], "must end in .gif or .mp4"),
                          (["--out", str(tmp_path / "no" / "x.gif")], "does not exist")]:
        assert cli.main(["video", "--run", str(run_dir), "--episodes", "1", *argv]) == 2
        assert message in capsys.readouterr().err
