"""`gtrl study`: the curve numbers on hand-made curves, bad input as one line, and the whole
study at smoke scale (every figure, report.md/.html, results.json; a re-run skips finished
stages; a stopped study continues)."""
import json
import math
import pathlib

import numpy as np
import pytest

from eval.study import curves
from cli import main as cli

PNG = b"\x89PNG\r\n\x1a\n"


def test_curve_numbers_by_hand():
    steps = [100, 200, 300, 400]
    assert curves.auc(steps, [0.0, 0.5, 1.0, 1.0]) == pytest.approx((0.25 + 0.75 + 1.0) * 100 / 300)
    assert curves.auc(steps, [0.2, math.nan, 0.2, 0.2]) == pytest.approx(0.2)   # gaps skipped
    assert curves.steps_to(steps, [0.1, 0.49, 0.5, 0.9], 0.5) == 300
    assert curves.steps_to(steps, [0.1, 0.2, 0.3, 0.4], 0.8) is None
    a, b = {"auc_success": 0.6}, {"auc_success": 0.25}
    assert curves.efficiency(a, b) == pytest.approx(140.0)
    assert math.isnan(curves.efficiency(a, {"auc_success": 0.0}))


def test_bad_input_is_one_line_and_overwrites_nothing(tmp_path, capsys):
    assert cli.main(["study", "--out", str(tmp_path / "a"), "--stages", "bogus"]) == 2
    assert "unknown stage" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(["study", "--scale", "huge", "--out", str(tmp_path / "a")])
    assert exc.value.code == 2
    capsys.readouterr()                                  # argparse's usage of that error
    other = tmp_path / "other"
    other.mkdir()
    (other / "study.json").write_text(json.dumps({"scale": "paper", "world": "lab", "sizes": {}}))
    before = (other / "study.json").read_text()
    assert cli.main(["study", "--scale", "smoke", "--out", str(other), "--stages", "methods"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds another study" in err
    assert (other / "study.json").read_text() == before and sorted(p.name for p in other.iterdir()) == ["study.json"]
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    assert cli.main(["study", "--scale", "smoke", "--out", str(tmp_path / "busy")]) == 2
    assert "not a study folder" in capsys.readouterr().err


@pytest.mark.slow
def test_smoke_study_end_to_end(tmp_path, capsys):
    out = tmp_path / "study"
    # a first, partial run (as a killed study leaves it): the methods stage only
    assert cli.main(["study", "--scale", "smoke", "--out", str(out), "--stages", "methods",
                     "--no-progress"]) == 0
    assert cli.main(["study", "--scale", "smoke", "--out", str(out), "--no-progress"]) == 0
    log = capsys.readouterr().out
    assert "methods: done already" in log
    stages = ("methods", "boxplot", "attention", "perturbation", "complexity", "ablation",
              "generalisation", "loop")
    pngs = list(out.glob("*/*.png"))
    assert {p.parent.name for p in pngs} == set(stages) - {"complexity", "generalisation"}
    for p in pngs:
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 2000, p
    results = json.loads((out / "results.json").read_text())
    assert set(results["stages"]) == set(stages)
    assert results["meta"]["scale"] == "smoke" and results["meta"]["machine"]["device"]
    report = (out / "report.md").read_text()
    for heading in ("Methods", "Success on the fixed evaluation set", "Attention", "perturbation",
                    "Complexity", "ablation", "Generalisation", "loop"):
        assert heading.lower() in report.lower()
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(pngs)
    t = results["stages"]["methods"]["table"]
    # runs named within the study folder: a committed results.json names no machine's folder
    assert results["stages"]["methods"]["runs"]["got_sac"] == "runs/shared/got_sac"
    runs = [r for lay in results["stages"]["methods"]["by_layout"].values() for r in lay.values()]
    assert all(r["train_wall_s"] > 0 for r in runs)
    assert f"(its {len(runs)} training runs: " in report
    assert str(out) not in json.dumps(results["stages"])
    assert set(t) == {"got_sac", "vit_sac", "convnet_sac", "gtrl"}
    for row in results["stages"]["boxplot"]["per_seed_success"].values():
        assert all(0.0 <= v <= 1.0 for v in row)
    assert "dwa" in results["stages"]["boxplot"]["table"]
    assert set(results["stages"]["loop"]["results"]) == set(t) | {"dwa"}
    pert = results["stages"]["perturbation"]             # GoT-SAC and GTRL, every agent
    assert set(pert["policies"]) == {"got_sac", "gtrl"}
    assert pert["modes"] == ["none", "scale", "readout_top1_scale"]
    for res in pert["policies"].values():              # 2 seeds x 3 episodes from seed 20
        assert res["seeds"] == [20, 21] and res["episodes_per_seed"] == 3 and res["agents"] == 2
        stats = res["attention"]
        assert stats["frames"] >= 3 and 0 < stats["max_weight"] <= 1
        assert 0 <= stats["latent_fraction_above"] <= 1 and stats["latent_rows"] < stats["rows"]
        assert res["threshold_never_reached"] == (stats["rows_above"] == 0)
        assert list(res["modes"]) == pert["modes"]
        for mode, r in res["modes"].items():
            assert [row["seed"] for row in r["per_seed"]] == [20, 21] and len(r["per_agent"]) == 2
            assert 0 <= r["summary"]["success"]["mean"] <= 1
            assert r["drop"]["n"] == 2 and r["drop"]["strata"] == 2
            if mode == "scale" and stats["latent_rows_above"] == 0 and stats["rows_above"] == 0:
                assert r["same_outcomes_as_none"] and r["drop"]["effect"] == 0
    # the verdict table heads the report: every claim, each with its verdict
    assert report.index("Verdict") < report.index("Methods")
    for claim in ("GoT-SAC learns faster than ViT-SAC", "GTRL has the best final success",
                  "Gini higher", "cutting the key attention drops success: GoT-SAC",
                  "heads × blocks", "unseen office", "four-goal loop"):
        line = next(l for l in report.splitlines() if claim in l)
        assert any(f"**{v}**" in line for v in ("holds", "does not hold", "inconclusive",
                                                "not run")), line
    assert "**not run**" in next(l for l in report.splitlines() if "unseen office" in l)
    att = results["stages"]["attention"]["models"]
    for name in ("got_sac", "vit_sac", "gtrl"):
        assert att[name]["agents"] == 2 and len(att[name]["per_agent"][0]["gini_per_head"]) == 1
    assert att["vit_sac"]["summary"]["tv_swapped"]["value"] == 0     # its goal joins after
    # the smoke generalisation (the lab, the boxplot's set) reads the boxplot's evaluations
    general = results["stages"]["generalisation"]["table"]["lab"]
    assert not list((out / "generalisation").glob("eval_*.json"))
    assert {k: v["success"] for k, v in general.items()} == \
        {k: v["success"] for k, v in results["stages"]["boxplot"]["table"].items() if k != "dwa"}
    gini = results["stages"]["attention"]["models"]["got_sac"]["gini_per_episode"]
    assert len(gini) == 2 and all(0.0 <= g <= 1.0 for g in gini)
    # a finished study re-runs in seconds: every stage is skipped
    assert cli.main(["study", "--scale", "smoke", "--out", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("done already") == len(stages)
    assert np.isfinite(results["stages"]["complexity"]["models"]["got_sac"]["inference_ms_numpy"])
    from eval import protocol                  # every stage let its compiled programs go
    from train import loop
    assert loop.cached_programs() == 0 and protocol.cached_runners() == 0


@pytest.mark.skipif(not pathlib.Path("/proc/self/maps").is_file(), reason="Linux /proc only")
def test_release_compiled_gives_the_memory_maps_back():
    """Each compiled CPU program holds memory maps; a whole demo study in one process once
    passed vm.max_map_count (LLVM: "Cannot allocate memory"). release_compiled frees them."""
    import jax
    import jax.numpy as jnp

    import eval.protocol  # noqa: F401 - imported by release_compiled: load before counting
    import train.loop  # noqa: F401
    from eval.study.core import release_compiled
    maps = lambda: len(pathlib.Path("/proc/self/maps").read_text().splitlines())
    fns = [jax.jit(lambda x, i=i: jnp.sin(x) * i + jnp.cos(x) ** i) for i in range(40)]
    jnp.ones(3).block_until_ready()
    base = maps()
    for f in fns:
        f(jnp.ones(64)).block_until_ready()
    grown = maps() - base
    assert grown >= 40                          # at least one map per compiled program
    release_compiled()
    assert maps() - base < grown / 4


def test_a_folder_from_before_a_new_scale_field_still_opens(tmp_path):
    """A study folder written before a StudyScale field existed holds the same study when the
    new field is at its default; at another value it is another study (parallel_methods
    excepted: it schedules the runs, the numbers are the same)."""
    import dataclasses
    import pathlib

    from eval.study.core import Study
    from eval.study.scales import scale
    from gtrl_common.errors import GTRLError

    demo = scale("demo")
    study = Study(pathlib.Path(tmp_path / "s"), demo)
    study.open()
    saved = json.loads((tmp_path / "s" / "study.json").read_text())
    del saved["sizes"]["planner"]                         # as an older version wrote it
    (tmp_path / "s" / "study.json").write_text(json.dumps(saved))
    study.open()
    # how many runs train at once is not what they are: the same study, resumable either way
    Study(pathlib.Path(tmp_path / "s"), dataclasses.replace(demo, parallel_methods=3)).open()
    other = Study(pathlib.Path(tmp_path / "s"), dataclasses.replace(demo, planner={"memory_scans": 0}))
    with pytest.raises(GTRLError, match="holds another study"):
        other.open()


def test_set_changes_the_scale_sizes_and_names_bad_settings(tmp_path, capsys):
    """`--set` overrides of a scale: dict fields merge one key, tuples accept lists, a wrong
    name or type is one line (before any folder exists), and the report names every change."""
    from eval.study.report import blocks
    from eval.study.scales import overrides_of, scale
    from gtrl_common.errors import GTRLError

    sc = scale("paper", {"total_steps": 20000, "env.max_steps": 150, "train.checkpoint_every": 20,
                         "ablation_heads": [2, 4], "perturb_modes": "none"})
    assert sc.total_steps == 20000 and sc.env == {"max_steps": 150}
    assert sc.ablation_heads == (2, 4) and sc.perturb_modes == ("none",)
    assert scale("demo", {"env.max_steps": 80}).env["goal_max_distance"] == 3.0   # merged
    assert overrides_of(scale("paper")) == {}
    assert set(overrides_of(sc)) == {"total_steps", "env", "train", "ablation_heads", "perturb_modes"}
    for bad, match in [({"nope": 1}, "unknown study setting 'nope'"), ({"name": "x"}, "unknown"),
                       ({"seeds": "many"}, "expected int"), ({"total_steps": 1.5}, "expected int")]:
        with pytest.raises(GTRLError, match=match):
            scale("paper", bad)
    for argv, match in [(["--set", "total_steps"], "FIELD=VALUE"),
                        (["--set", "train.nope=1"], "nope"), (["--set", "seeds=x"], "expected int")]:
        assert cli.main(["study", "--scale", "smoke", "--out", str(tmp_path / "s"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err
        assert not (tmp_path / "s").exists()
    meta = {"scale": "paper", "world": "lab", "command": "gtrl study", "commit": "x",
            "machine": {"device": "gpu", "cpu_count": 16, "cpu": "x86", "jax": "0.11"},
            "overrides": {"total_steps": 20000}}
    text = " ".join(str(x) for blk in blocks({}, meta, sc) for x in blk[1:])
    assert "changed sizes" in text and "total_steps = 20000" in text


def test_demonstrations_are_collected_once_when_threads_ask_together(tmp_path, monkeypatch):
    """Ablation runs training in threads may each need the demonstrations first: one thread
    collects them, the others wait and load the same folder."""
    import threading
    import time

    from eval.study.core import Study
    from eval.study.scales import scale
    from train import demonstrations

    calls = []

    def collect(*args, **kwargs):
        calls.append(threading.get_ident())
        time.sleep(0.3)                               # both threads are inside at once without the lock
        return "frames", "goal", "action", "start", {}

    def save(folder, *args):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "manifest.json").write_text("{}")

    monkeypatch.setattr(demonstrations, "collect", collect)
    monkeypatch.setattr(demonstrations, "save", save)
    monkeypatch.setattr(demonstrations, "load", lambda folder: str(folder))
    monkeypatch.setattr("eval.study.core.Expert", lambda env: None)
    study = Study(tmp_path / "s", scale("smoke"))
    study.open()
    got = []
    threads = [threading.Thread(target=lambda: got.append(study.demos())) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and got == [str(tmp_path / "s" / "demos")] * 3


def test_a_forced_stage_forgets_its_kept_evaluations(tmp_path):
    """--force STAGE evaluates again: the stage's kept per-policy evaluations go, its result
    (until the new one replaces it) and everything else stay."""
    from eval.study import forget_evaluations
    d = tmp_path / "boxplot"
    d.mkdir()
    for name in ("eval_got_sac_lab.json", "eval_dwa_lab.json", "result.json", "success_boxplot.png"):
        (d / name).write_text("{}")
    assert forget_evaluations(d) == ["eval_dwa_lab.json", "eval_got_sac_lab.json"]
    assert sorted(p.name for p in d.iterdir()) == ["result.json", "success_boxplot.png"]
    assert forget_evaluations(tmp_path / "not_there") == []
