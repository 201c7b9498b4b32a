"""`gtrl sweep`: the grid, its trials one after another here and as tasks on a local Ray
instance (2 CPUs, started here), resume without re-running a finished trial, the tables.

The trials are the session's smoke config (conftest SMOKE) cut to one chunk with `seed`
varying: `seed` reaches the compiled program as an argument, so every trial here runs the
program the session compiled (and a Ray worker loads it from the session's compile cache).
"""
import csv
import json
import shutil

import pytest

from conftest import SMOKE
from gtrl_common.errors import GTRLError
from train import run as run_lib
from train import sweep

SPEC = sweep.SweepSpec.from_dict({"preset": "smoke", "seeds": SMOKE.seeds,
                                  "grid": {"seed": [0, 1]},
                                  "fixed": {"total_steps": SMOKE.chunk_steps, "progress": False}})


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_grid_parsing_and_trials():
    spec = sweep.SweepSpec.from_dict({"preset": "smoke", "worlds": ["open_room", "lab"],
                                      "grid": sweep.parse_grid(["actor_lr=1e-3,3e-4", "seed=0,10"]),
                                      "fixed": {"env": {"image_width": 16}}})
    grid = sweep.trials(spec)
    assert len(grid) == 8 and grid[0].values == (("world", "open_room"), ("actor_lr", 1e-3),
                                                 ("seed", 0))
    assert grid[0].combination == grid[1].combination == "world=open_room actor_lr=0.001"
    cfg = sweep.trial_config(spec, grid[-1])
    assert (cfg.world, cfg.sac.actor_lr, cfg.seed, cfg.env.image_width) == ("lab", 3e-4, 10, 16)
    # a SAC field by its name in the group (sac.actor_lr, as TOML's [grid] sac.actor_lr = [...]
    # or [grid.sac] gives it), or by its older flat name (actor_lr above): the same trial
    nested = sweep.SweepSpec.from_dict({**spec.to_dict(), "grid": {"sac": {"actor_lr": [1e-3, 3e-4]},
                                                                   "seed": [0, 10]}})
    assert nested.grid[0] == ("sac.actor_lr", (1e-3, 3e-4))
    assert sweep.trial_config(nested, sweep.trials(nested)[-1]) == cfg
    assert sweep.parse_grid(["env.pedestrians=0,8"]) == {"env.pedestrians": [0, 8]}
    for bad in (["actor_lr"], ["actor_lr=1,2", "actor_lr=3"]):
        with pytest.raises(GTRLError):
            sweep.parse_grid(bad)
    with pytest.raises(GTRLError, match="unknown field"):
        sweep.trial_config(sweep.SweepSpec(grid=(("actor_rate", (1.0,)),)),
                           sweep.Trial(0, (("actor_rate", 1.0),)))
    with pytest.raises(GTRLError, match=r"unknown field 'sac.actor_rate'.*'sac.actor_lr'"):
        sweep.trial_config(sweep.SweepSpec(), sweep.Trial(0, (("sac.actor_rate", 1.0),)))
    with pytest.raises(GTRLError, match="sweep trial 000"):   # invalid values found up front
        sweep.trial_config(sweep.SweepSpec(), sweep.Trial(0, (("sac.gamma", 2.0),)))


def test_cli_help_and_spec_errors(tmp_path, capsys):
    from cli.main import build_parser, main
    text = build_parser().parse_args(["sweep", "--out", "x"]).parser.format_help()
    assert "--backend {local,ray}" in text and "Ray task per trial" in text
    assert "one after another in this process" in text and "[grid]" in text
    grid = tmp_path / "g.toml"
    grid.write_text('preset = "smoke"\nseeds = 2\n[grid]\nseed = [0, 1]\n[fixed]\n'
                    'env.image_width = 16\n')
    spec = sweep.load_spec(grid)          # what `--grid FILE` reads
    assert spec.grid == (("seed", (0, 1)),) and spec.fixed == (("env.image_width", 16),)
    dotted = tmp_path / "d.toml"       # a dotted grid key is a TOML sub-table
    dotted.write_text('[grid]\nsac.actor_lr = [1e-3, 3e-4]\n')
    assert sweep.load_spec(dotted).grid == (("sac.actor_lr", (1e-3, 3e-4)),)
    cases = [(["--grid", str(grid), "--seeds", "2"], "drop --seeds"),
             (["--sweep", "actor_lr"], "NAME=V1,V2"),
             (["--sweep", "seeds=1,2"], "agents per trial"),
             (["--resume"], "no sweep.json")]
    for flags, message in cases:
        assert main(["sweep", "--out", str(tmp_path / "o"), *flags]) == 2
        assert message in capsys.readouterr().err
    grid.write_text("preset = [")
    assert main(["sweep", "--out", str(tmp_path / "o"), "--grid", str(grid)]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_stats_iqm_against_hand_values():
    s = sweep._stats("return", [1.0, 2.0, 3.0, 4.0, 100.0, float("nan"), 5.0, 6.0, 7.0])
    # 8 finite values, the middle half (drop 2 each side): 3, 4, 5, 6
    assert s["return_iqm"] == pytest.approx(4.5)
    assert s["return_mean"] == pytest.approx(128 / 8)
    assert s["return_iqm_low"] <= 4.5 <= s["return_iqm_high"]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")   # ray.init starts its processes
def test_sweep_locally_then_on_ray_resumes_without_rerunning(smoke_run_dir, tmp_path,
                                                            monkeypatch):
    reference = [r for r in rows(smoke_run_dir["dir"] / "metrics_per_seed.csv") if r["chunk"] == "0"]
    calls = []
    real_train = run_lib.train
    monkeypatch.setattr(run_lib, "train", lambda cfg, out, **kw: (calls.append(out),
                                                                   real_train(cfg, out, **kw))[1])
    local = tmp_path / "local"
    grid = sweep.prepare(SPEC, local, resume=False)
    sweep.run_trial(SPEC.to_dict(), 0, str(local))        # the sweep is killed after trial 0
    with pytest.raises(GTRLError, match="--resume"):
        sweep.run_sweep(SPEC, local)
    summary = sweep.run_sweep(SPEC, local, resume=True)
    assert [c.name for c in calls] == [t.name for t in grid]      # trial 0 ran once
    table = rows(local / "results.csv")
    assert [(r["trial"], r["seed"]) for r in table] == [(grid[0].name, "0"), (grid[0].name, "1"),
                                                         (grid[1].name, "1"), (grid[1].name, "2")]
    for mine, ref in zip(table[:2], reference):        # seed 0 = the session run's chunk 0
        for k in ("return", "success_rate", "episode_length"):
            assert float(mine[k]) == pytest.approx(float(ref[k]), rel=1e-5, nan_ok=True)
    assert float(table[1]["return"]) == pytest.approx(float(table[2]["return"]), rel=1e-4)
    assert len(summary) == 1 and summary[0]["agents"] == 4       # the repeats pooled

    ray = pytest.importorskip("ray")
    on_ray = tmp_path / "ray"
    sweep.prepare(SPEC, on_ray, resume=False)
    shutil.copytree(local / "trials" / grid[0].name, on_ray / "trials" / grid[0].name)
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 << 20,
             log_to_driver=False)
    try:
        calls.clear()
        sweep.run_sweep(SPEC, on_ray, resume=True, backend="ray")
    finally:
        ray.shutdown()
    assert calls == []                                  # trial 1 ran in a Ray worker
    done = json.loads((on_ray / "trials" / grid[1].name / "result.json").read_text())
    assert done["seeds"] == [1, 2]
    for a, b in zip(rows(on_ray / "results.csv"), table):
        assert a["trial"] == b["trial"] and a["seed"] == b["seed"]
        assert float(a["return"]) == pytest.approx(float(b["return"]), rel=1e-4, nan_ok=True)
