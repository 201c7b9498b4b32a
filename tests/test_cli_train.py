"""`gtrl train` / `gtrl eval` command lines: presets, overrides, bad input -> one error line."""
import dataclasses
import json
import subprocess
import sys

import pytest

from cli import main as cli
from train import train_config as tc


def _gtrl(*args):
    return subprocess.run([sys.executable, "-m", "cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_bad_preset_is_one_line_exit_2_without_traceback(tmp_path):
    proc = _gtrl("train", "--preset", "nope", "--out", str(tmp_path / "r"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith("gtrl train: error: unknown preset 'nope'")
    assert "smoke" in lines[0]


def test_unknown_flag_is_an_argparse_error(tmp_path):
    proc = _gtrl("train", "--preset", "smoke", "--out", str(tmp_path), "--env.no-such-field", "1")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "unrecognized arguments: --env.no-such-field" in proc.stderr


@pytest.mark.parametrize("flags,message", [
    (["--batch-size", "0"], "batch_size must be an integer >= 1"),
    (["--sac.gamma", "1.5"], "sac.gamma must be in [0, 1)"),
    (["--actor-lr", "3e-4"], "did you mean --sac.actor-lr? (the SAC flags are now sac.*)"),
    (["--chunk-steps", "101"], "must be a multiple of num_envs"),
    (["--env.image-width", "18"], "not divisible by the patch grid"),
    (["--env.channels", "2"], "channels must be 1 (grey) or 3 (RGB)"),
    (["--model.critic-layout", "both"], "invalid choice"),
    (["--init", "/no/such/file.npz"], "does not exist"),
    (["--stop-after", "0"], "--stop-after must be >= 1"),
    (["--sweep", "actor_lr=1e-3,3e-4,1e-4", "--seeds", "2"], "seeds (2) must be a multiple"),
    (["--sweep", "lr=1e-3"], "NAME one of ['actor_lr'"),
    (["--sweep", "tau=0.01,0.02", "--sac.tau", "0.05"],
     "--sac.tau and --sweep tau=... both set sac.tau"),
])
def test_bad_overrides_give_clear_errors(flags, message, tmp_path, capsys):
    try:
        code = cli.main(["train", "--preset", "smoke", "--out", str(tmp_path / "r"), *flags])
    except SystemExit as e:                   # argparse's own errors (choices)
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err


def test_bad_paths(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    cases = [
        (["train", "--preset", "smoke", "--out", str(tmp_path / "full")], "already exists"),
        (["train", "--out", str(tmp_path / "missing"), "--resume"], "has no config.json"),
        (["eval", "--run", str(tmp_path / "missing")], "is not a folder"),
        (["eval", "--run", str(tmp_path / "full")], "no checkpoints/ folder"),
        (["eval", "--checkpoint", str(tmp_path / "full")], "not a checkpoint folder"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, (argv, err)


def test_overrides_layer_over_presets():
    from envs.env_config import EnvConfig
    from gtrl_common import dataclass_flags
    from gtrl_jax.model_config import ModelConfig
    parser = cli.build_parser()
    ns = parser.parse_args(["train", "--preset", "smoke", "--out", "x", "--seeds", "3",
                            "--env.image-width", "32", "--env.image-height", "24",
                            "--model.blocks", "2", "--no-progress"])
    train_kw = dataclass_flags.overrides(ns, tc.TrainConfig, skip=("env", "model"))
    env_kw = dataclass_flags.overrides(ns, EnvConfig, prefix="env.")
    model_kw = dataclass_flags.overrides(ns, ModelConfig, prefix="model.")
    cfg = tc.build(tc.preset(ns.preset), train_kw, env_kw, model_kw)
    assert cfg.seeds == 3 and cfg.progress is False and cfg.model.blocks == 2
    assert (cfg.env.image_width, cfg.env.image_height, cfg.image_shape) == (32, 24, (24, 32, 12))
    assert cfg.batch_size == tc.preset("smoke").batch_size        # untouched fields stay
    # JSON round trip of the resolved config (the run folder's config.json)
    assert tc.from_dict(cfg.to_dict()) == cfg


def test_presets_are_valid_and_paper_matches_reference():
    assert set(tc.PRESETS) == {"paper", "fast", "smoke", "demo", "lab-crowd"}
    crowd = tc.preset("lab-crowd")
    assert crowd.env.pedestrians == 8 and crowd.world == "lab"
    assert dataclasses.replace(crowd.env, pedestrians=0) == tc.preset("paper").env   # else the paper's
    p = tc.preset("paper")
    s = p.sac
    assert (p.num_envs, p.batch_size, p.buffer_size, s.actor_lr, s.critic_lr, s.alpha_lr,
            s.gamma, s.tau, p.updates_per_step, p.total_steps, s.init_alpha) == \
           (1, 32, 20_000, 1e-3, 1e-3, 1e-4, 0.99, 0.005, 1, 100_000, 1.0)
    assert s.target_entropy is None and p.model.action_dim == 2 and p.env.max_steps == 200
    assert (p.env.image_width, p.env.image_height, p.model.encoder) == (160, 120, "got")
    for name, cfg in tc.PRESETS.items():
        assert tc.from_dict(cfg.to_dict()) == cfg, name


def test_help_lists_nested_flags():
    text = cli.build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    for flag in ("--preset", "--seeds", "--resume", "--init", "--env.image-width",
                 "--model.blocks", "--model.critic-layout", "--updates-per-step"):
        assert flag in text


def test_a_nested_config_is_a_group_of_flags():
    """EnvConfig.randomization (a RandomizationConfig) is `--env.randomization.*` in train and
    eval, `--randomization.*` in render (whose EnvConfig flags have no prefix); its flags come
    back as dotted overrides that `replace` and `build` route into the group; --help shows the
    group under its own heading."""
    from envs.env_config import EnvConfig, RandomizationConfig
    from gtrl_common import dataclass_flags
    from gtrl_common.errors import GTRLError
    parser = cli.build_parser()
    ns = parser.parse_args(["train", "--out", "x", "--env.randomization.hue", "0.15",
                            "--env.randomization.gamma", "0.8", "1.2", "--env.image-width", "32"])
    env_kw = dataclass_flags.overrides(ns, EnvConfig, prefix="env.")
    assert env_kw == {"image_width": 32, "randomization.hue": 0.15,
                      "randomization.gamma": (0.8, 1.2)}
    assert dataclass_flags.overrides(ns, tc.TrainConfig, skip=("env", "model")) == {}
    cfg = tc.build(tc.preset("smoke"), {}, env_kw, {})
    assert cfg.env.randomization == RandomizationConfig(hue=0.15, gamma=(0.8, 1.2))
    assert cfg.env.image_width == 32 and tc.from_dict(cfg.to_dict()) == cfg
    sub = parser._subparsers._group_actions[0].choices
    for command, flag in (("train", "--env.randomization.light-deg"),
                          ("eval", "--env.randomization.light-deg"),
                          ("render", "--randomization.light-deg")):
        text = sub[command].format_help()
        heading = f"RandomizationConfig fields ({flag.rsplit('.', 1)[0]}.*)"
        assert heading in text and flag in text, command
        group = text[text.index(heading):]
        assert "Domain randomisation drawn per episode" in group   # the field's docstring
        assert "Light direction jitter" in group and "--env.image-width" not in group
    # replace: a whole group, a dict of its fields and dotted keys (those over the whole)
    base = EnvConfig()
    both = dataclass_flags.replace(base, randomization=RandomizationConfig(hue=0.1),
                                   **{"randomization.blur_p": 0.5})
    assert both.randomization == RandomizationConfig(hue=0.1, blur_p=0.5)
    assert dataclass_flags.replace(base, randomization={"hue": 0.1}) == \
        dataclass_flags.replace(base, **{"randomization.hue": 0.1})
    with pytest.raises(GTRLError, match=r"\['randomization.hu'\].*FIELD one of \[.*'hue'"):
        dataclass_flags.replace(base, **{"randomization.hu": 0.1})




def _printed_config(argv, capsys):
    assert cli.main(["train", *argv, "--print-config"]) == 0
    return json.loads(capsys.readouterr().out)


def test_init_drops_random_warmup_unless_asked(tmp_path, capsys):
    init = tmp_path / "policy.npz"
    init.write_bytes(b"x")                     # resolving the flags only checks that it exists
    base = ["--preset", "demo", "--init", str(init)]
    cfg = _printed_config([*base, "--out", str(tmp_path / "a")], capsys)
    assert tc.preset("demo").random_steps > 0 and cfg["random_steps"] == 0
    cfg = _printed_config([*base, "--out", str(tmp_path / "b"), "--random-steps", "64"], capsys)
    assert cfg["random_steps"] == 64
    cfg = _printed_config(["--preset", "demo", "--out", str(tmp_path / "c")], capsys)
    assert cfg["random_steps"] == tc.preset("demo").random_steps
    assert not any(tmp_path.glob("[abc]"))     # --print-config creates nothing


def test_print_config_of_a_preset_and_the_hot_start_defaults(tmp_path, capsys):
    cfg = _printed_config(["--preset", "smoke", "--out", str(tmp_path / "a")], capsys)
    assert cfg == json.loads(json.dumps(tc.preset("smoke").to_dict()))   # tuples as lists
    init = tmp_path / "policy.npz"
    init.write_bytes(b"x")
    cfg = _printed_config(["--preset", "smoke", "--out", str(tmp_path / "b"), "--init", str(init),
                           "--sac.init-alpha", "0.5"], capsys)
    assert cfg["sac"]["init_alpha"] == 0.5                          # a flag wins over the default
    assert cfg["sac"]["actor_delay"] == tc.HOT_START["sac.actor_delay"]   # the hot start's
    text = cli.build_parser()._subparsers._group_actions[0].choices["pretrain"].format_help()
    assert "--preset" in text


@pytest.mark.slow
def test_pretrain_preset_takes_that_presets_model(tmp_path, capsys):
    from test_demonstrations import tiny_demos_dir
    out = tmp_path / "pre"
    assert cli.main(["pretrain", "--demos", tiny_demos_dir(), "--preset", "smoke", "--epochs", "1",
                     "--out", str(out)]) == 0
    meta = json.loads(__import__("numpy").load(out / "policy.npz")["__meta__"].tobytes())
    assert meta["model"]["dim"] == tc.preset("smoke").model.dim


def test_config_file_with_the_flat_sac_fields_of_older_versions(tmp_path, capsys):
    """A config file (or config.json) from before the sac group: its top-level actor_lr etc.
    load into TrainConfig.sac, and count as set for --init's hot-start defaults."""
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"seeds": 2, "actor_lr": 3e-4, "actor_delay": 7}))
    init = tmp_path / "policy.npz"
    init.write_bytes(b"x")
    cfg = _printed_config(["--config", str(path), "--out", str(tmp_path / "a"),
                           "--init", str(init)], capsys)
    default = json.loads(json.dumps(tc.TrainConfig().to_dict()))
    hot = {k.removeprefix("sac."): v for k, v in tc.HOT_START.items() if k.startswith("sac.")}
    assert hot["actor_delay"] != 7
    assert cfg == {**default, "seeds": 2,
                   "sac": {**default["sac"], **hot, "actor_lr": 3e-4, "actor_delay": 7}}


def test_config_file_from_print_config_with_flags_over_it(tmp_path, capsys):
    printed = _printed_config(["--preset", "smoke", "--out", str(tmp_path / "a"), "--seeds", "2"],
                              capsys)
    path = tmp_path / "smoke.json"
    path.write_text(json.dumps(printed))
    cfg = _printed_config(["--config", str(path), "--out", str(tmp_path / "b"), "--seed", "3",
                           "--env.max-steps", "40"], capsys)
    assert cfg == {**printed, "seed": 3, "env": {**printed["env"], "max_steps": 40}}
    # a run folder's config.json (with its _preset) and a partial file (the rest: defaults)
    path.write_text(json.dumps({**printed, "_preset": "smoke"}))
    assert _printed_config(["--config", str(path), "--out", str(tmp_path / "c")], capsys) == printed
    path.write_text(json.dumps({"seeds": 2, "env": {"max_steps": 50}}))
    cfg = _printed_config(["--config", str(path), "--out", str(tmp_path / "d")], capsys)
    default = json.loads(json.dumps(tc.TrainConfig().to_dict()))       # tuples as lists
    assert cfg == {**default, "seeds": 2, "env": {**default["env"], "max_steps": 50}}
    assert not any(tmp_path.glob("[abcd]"))


@pytest.mark.parametrize("content,extra,message", [
    (None, [], "cannot read config file"),
    ("{not json", [], "is not JSON"),
    ("[1, 2]", [], "must hold a JSON object"),
    ('{"seedz": 2}', [], "unknown field(s) ['seedz']"),
    ('{"env": {"image_widht": 16}}', [], "unknown env field(s) ['image_widht']"),
    ('{"env": 3}', [], "'env' must be an object"),
    ('{"gamma": 2}', [], "sac.gamma must be in [0, 1)"),       # a flat SAC field of old
    ('{"sac": {"gama": 0.9}}', [], "unknown sac field(s) ['gama']"),
    ('{"sac": 0.9}', [], "'sac' must be an object"),
    ('{"eval_every": 0, "stop_at_success": 0.5}', [], "stop_at_success needs evaluations"),
    ('{}', ["--preset", "smoke"], "not with --preset"),
    ('{}', ["--resume"], "not with --resume"),
])
def test_bad_config_files_are_one_line(content, extra, message, tmp_path, capsys):
    path = tmp_path / "c.json"
    if content is not None:
        path.write_text(content)
    assert cli.main(["train", "--config", str(path), "--out", str(tmp_path / "r"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err, err


@pytest.mark.parametrize("flags,message", [
    (["--stop-at-success", "0.8"], "stop_at_success needs evaluations during training"),
    (["--eval-every", "2", "--stop-at-success", "1.5"], "stop_at_success must be a success rate"),
    (["--eval-every", "1", "--eval-episodes", "0"], "eval_episodes must be an integer >= 1"),
])
def test_bad_evaluation_flags(flags, message, tmp_path, capsys):
    assert cli.main(["train", "--preset", "smoke", "--out", str(tmp_path / "r"), *flags]) == 2
    assert message in capsys.readouterr().err
