"""The study scales' designs (eval/study/design.py): the cpu scale keeps the paper's model
structure and learning budget, every scale's encoders are equal in capacity, and the stages
after training read exported policies. Shapes and counts only (jax.eval_shape): nothing trains."""
from __future__ import annotations

import pytest

from gtrl_common.errors import GTRLError


def _design(name: str, overrides: dict | None = None) -> dict:
    from eval.study import design
    from eval.study.core import Study
    from eval.study.scales import scale
    return design.describe(Study(None, scale(name, overrides)))


def test_cpu_scale_keeps_the_papers_structure_and_learning_budget():
    from eval.study.core import METHODS, Study
    from eval.study.design import planned_updates
    from eval.study.scales import scale

    d = _design("cpu")
    t = d["transformer"]
    assert t["grid"] == [8, 8] and t["blocks"] >= 2 and t["heads"] >= 4
    assert t["tokens"] == 65 and t["goal_token_position"] == 0
    assert d["image"]["width"] >= 64 and d["image"]["height"] >= 48
    assert t["patch_px"][0] >= 6 and t["patch_px"][1] >= 8
    # ViT-SAC differs from GoT-SAC only in the readout (class token) and the goal concat
    assert t["vit_readout"] == "cls" and t["vit_position_embedding"] == "learned"
    assert d["capacity"]["within_limit"] and d["capacity"]["max_ratio"] <= 2.0
    assert d["sac"]["batch_size"] == 32 and d["sac"]["sampled_per_env_step"] == 32
    study = Study(None, scale("cpu"))
    assert set(study.layouts) == {"shared", "separate"}
    for name in METHODS:
        for layout in study.layouts:
            cfg = study.method_config(name, layout)
            assert cfg.model.critic_layout == layout
            assert planned_updates(cfg) >= 30_000, (name, layout)
    for name in ("got_sac", "vit_sac"):      # the paper's central comparison: >= 5 seeds
        assert d["methods"][name]["seeds"] >= 5
    # goals: d_hat spans [0.1, 0.8]; the office loop's legs (straight 3.6-6.8 m, paths up to
    # 7.7 m) lie inside the training range
    g = d["goals"]
    assert g["d_hat_at_start"][0] <= 0.1 and g["d_hat_at_start"][1] >= 0.8
    assert g["min_m"] <= 3.6 and g["max_m"] >= 7.7
    assert d["relaxed"], "the cpu scale says what it relaxes"


def test_demo_and_smoke_baselines_are_equal_in_capacity():
    """Every encoder within 2x of every other in parameters (the demo's ConvNet was 756 against
    the transformers' 12.8 k)."""
    for name in ("demo", "cpu"):
        counts = _design(name)["params"]
        n = [v["encoder"] for v in counts.values()]
        assert max(n) <= 2 * min(n), (name, counts)


def test_planned_updates_counts_the_warm_up():
    from train import train_config as tc

    from eval.study.design import planned_updates
    cfg = tc.build(tc.preset("paper"), {"total_steps": 1000, "chunk_steps": 100})
    assert planned_updates(cfg) == 1000          # learning_starts 1: from the first step
    cfg = tc.build(tc.preset("paper"), {"total_steps": 1000, "chunk_steps": 100, "num_envs": 4,
                                        "updates_per_step": 2, "learning_starts": 9})
    assert planned_updates(cfg) == (250 - 3 + 1) * 2      # ready after the 3rd vector step


def test_method_seeds_and_layouts_are_checked():
    from eval.study.core import Study
    from eval.study.scales import scale

    sc = scale("cpu", {"method_seeds.gtrl": 2})
    assert Study(None, sc).method_config("gtrl").seeds == 2
    assert Study(None, sc).method_config("got_sac").seeds == sc.seeds
    with pytest.raises(GTRLError, match="layouts"):
        scale("cpu", {"layouts": ["shared", "both"]})
    with pytest.raises(GTRLError, match="method_seeds"):
        scale("cpu", {"method_seeds.dqn": 2})


def test_alpha_settled_rule():
    """Settled = log alpha drifts at well under Adam's full rate (alpha_lr per update) over
    the last quarter; a short run at full rate is not settled however small its change."""
    import numpy as np

    from eval.study.stages import alpha_settled
    updates = np.arange(1, 21) * 1000
    falling = np.tile(np.exp(-1e-4 * updates), (3, 1))            # Adam's full rate
    res = alpha_settled(falling, updates, 1e-4)
    assert not res["alpha_settled"] and abs(res["alpha_drift_rate"] - 1.0) < 1e-6
    hovering = np.tile(np.r_[np.exp(-1e-4 * updates[:12]), np.full(8, np.exp(-1.2))], (3, 1))
    hovering[:, -1] *= 1.05                                       # noise around the level
    assert alpha_settled(hovering, updates, 1e-4)["alpha_settled"]
    short = np.tile(np.exp(-1e-4 * np.arange(1, 4) * 31), (2, 1))   # 93 updates: tiny change
    assert not alpha_settled(short, np.arange(1, 4) * 31, 1e-4)["alpha_settled"]


def test_a_run_without_checkpoints_is_read_from_its_exported_policies(tmp_path):
    """A study folder whose runs kept only config.json, the metrics and policies/ (as
    committed, or copied to another machine) resumes the stages after training: the run counts
    as trained (no training starts) and its agents are the exported weights."""
    import jax
    import numpy as np

    from eval.study.core import POLICIES, Study, agents, exported, write_json
    from eval.study.scales import scale
    from gtrl_jax.export import export_policy
    from gtrl_jax.networks import make_networks

    study = Study(tmp_path / "s", scale("smoke"), progress=False)
    study.open()
    cfg = study.method_config("got_sac")
    run = study.out / "runs" / "shared" / "got_sac"
    (run / POLICIES).mkdir(parents=True)
    write_json(run / "config.json", {**cfg.to_dict(), "_preset": "smoke"})
    nets = make_networks(cfg.model, cfg.image_shape)
    made = [nets.init(jax.random.PRNGKey(a)) for a in range(cfg.seeds)]
    for a, p in enumerate(made):
        export_policy(p, cfg.model, run / POLICIES / f"agent_{a}.npz", cfg.env)
    assert not exported(run, cfg)                 # no manifest yet: not finished
    write_json(run / POLICIES / "manifest.json",
               {"agents": cfg.seeds, "chunk": cfg.num_chunks - 1, "env_steps": cfg.total_steps,
                "num_chunks": cfg.num_chunks,
                "files": [f"agent_{a}.npz" for a in range(cfg.seeds)]})
    assert exported(run, cfg)
    assert study.method_run("got_sac") == run and not (run / "checkpoints").exists()
    got = agents(run)
    assert len(got) == cfg.seeds
    for (params, c), want in zip(got, made):
        assert c.model == cfg.model and set(params) == {"encoder", "actor"}
        for a, b in zip(jax.tree_util.tree_leaves(params["encoder"]),
                        jax.tree_util.tree_leaves(want["encoder"])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a longer run of the same name is not finished by these files
    longer = study.method_config("got_sac")
    from gtrl_common import dataclass_flags
    assert not exported(run, dataclass_flags.replace(longer, total_steps=cfg.total_steps * 2))


def test_the_relaxed_text_does_not_make_another_study(tmp_path):
    """A study folder resumes when only the scale's description of what it relaxes changed
    (the sizes decide what a study is, not their wording)."""
    import dataclasses

    from eval.study.core import Study
    from eval.study.scales import scale

    sc = scale("smoke")
    Study(tmp_path / "s", sc).open()
    Study(tmp_path / "s", dataclasses.replace(sc, relaxed=("reworded",))).open()
    with pytest.raises(GTRLError, match="another study"):
        Study(tmp_path / "s", dataclasses.replace(sc, seeds=3)).open()


def test_run_record_reads_updates_and_alpha_from_the_run_log(tmp_path):
    """The methods stage's per-run record: updates per agent from the log's updates/s over
    steps/s, alpha per seed and chunk, and the curves against env steps and updates."""
    import csv

    import numpy as np

    from eval.study.core import Study
    from eval.study.scales import scale
    from eval.study.stages import _run_record
    from train.run_log import COLUMNS, SEED_COLUMNS

    study = Study(tmp_path / "s", scale("smoke"))
    cfg = study.method_config("got_sac")              # chunks of 100 env steps, 2 envs
    run = tmp_path / "run"
    run.mkdir()
    per_chunk_updates = [49, 50]
    alpha = [[0.99, 0.98], [0.995, 0.985]]             # [seed][chunk]
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS)
        w.writeheader()
        for c, u in enumerate(per_chunk_updates):
            w.writerow({k: 0 for k in COLUMNS} | {"chunk": c, "env_steps": (c + 1) * 100,
                                                  "steps_per_s": 400.0, "updates_per_s": 4.0 * u})
    with open(run / "metrics_per_seed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, SEED_COLUMNS)
        w.writeheader()
        for c in range(2):
            for s in range(2):
                w.writerow({k: 0 for k in SEED_COLUMNS} | {
                    "chunk": c, "seed": s, "env_steps": (c + 1) * 100, "episodes": 2,
                    "success_rate": 0.5 * c, "return": 1.0 + c, "alpha": alpha[s][c]})
    r = _run_record(study, "shared", "got_sac", run)
    assert r["updates_per_agent"] == 99 and r["curves"]["updates"] == [49, 99]
    assert r["curves"]["env_steps"] == [100, 200] and r["seeds"] == 2
    assert r["final_alpha"] == [0.98, 0.985]
    assert np.allclose(r["curves"]["alpha"], alpha)
    assert r["summary"]["final_success"] == 0.5
    assert not r["alpha_settled"]          # it fell at nearly Adam's full rate for 50 updates
    assert cfg.chunk_steps == 100


def test_a_flat_sac_field_in_a_study_setting_or_folder_is_the_groups(tmp_path):
    """`--set train.actor_lr=...` (the flat name of before TrainConfig.sac) sets sac.actor_lr,
    and a study folder that saved the flat name reopens as the same study."""
    import json

    from eval.study.core import Study
    from eval.study.scales import scale
    flat = scale("smoke", {"train.actor_lr": 3e-4})
    assert flat.train == {"sac.actor_lr": 3e-4} == scale("smoke", {"train.sac.actor_lr": 3e-4}).train
    assert scale("cpu").train["sac.two_encoder_passes"] is True
    study = Study(tmp_path / "s", flat)
    assert study.base_config().sac.actor_lr == 3e-4
    assert _design("cpu")["sac"]["gamma"] == 0.99
    study.open()
    path = tmp_path / "s" / "study.json"
    saved = json.loads(path.read_text())
    saved["sizes"]["train"] = {"actor_lr": 3e-4}         # as the older version saved it
    path.write_text(json.dumps(saved))
    study.open()                                          # the same study: no error
    with pytest.raises(GTRLError, match="holds another study"):
        Study(tmp_path / "s", scale("smoke", {"train.sac.actor_lr": 1e-4})).open()


def test_the_seed_counts_are_named_per_method_where_they_differ():
    from eval.study.core import seeds_text
    from eval.study.scales import scale
    assert seeds_text(scale("cpu")) == "seeds: GoT-SAC 5, ViT-SAC 5, ConvNet-SAC 2, GTRL 2"
    assert seeds_text(scale("demo")) == "3 seeds per method"
