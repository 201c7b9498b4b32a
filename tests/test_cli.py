"""The `gtrl` command line as its users expect: every command's --help, no abbreviated flags,
one-line argparse errors with a hint, --version."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cli import main as cli

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    """Every subcommand of the registry (cli/commands/*.py): a new command is covered too."""
    return sorted({module.NAME for module in cli._command_modules()})


def _exit_code(argv) -> int:
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def test_the_registry_finds_the_commands():
    assert {"train", "eval", "baseline", "render", "export"} <= set(_commands())


@pytest.mark.parametrize("command", _commands())
def test_help_of_every_command(command, capsys):
    assert _exit_code([command, "--help"]) == 0       # an exception here fails the test
    out = capsys.readouterr()
    assert out.out.startswith(f"usage: gtrl {command}") and "Traceback" not in out.err


def test_help_with_a_percent_sign_in_a_config_docstring(capsys):
    # PlannerConfig's docstrings say "office 81 %": argparse %-formats help strings
    assert _exit_code(["baseline", "--help"]) == 0
    assert "office 81 % vs" in capsys.readouterr().out


@pytest.mark.parametrize("argv,flag", [
    (["train", "--preset", "smoke", "--total-step", "3"], "--total-step"),
    (["train", "--preset", "smoke", "--env.image-w", "32"], "--env.image-w"),
    (["eval", "--run", "r", "--episode", "3"], "--episode"),
])
def test_flags_are_never_abbreviated(argv, flag, capsys, tmp_path):
    assert _exit_code([*argv, "--out", str(tmp_path / "r")] if argv[0] == "train" else argv) == 2
    err = capsys.readouterr().err
    assert f"unrecognized arguments: {flag}" in err
    assert not (tmp_path / "r").exists()


def test_an_unknown_flag_is_one_line_with_a_hint(capsys, tmp_path):
    assert _exit_code(["train", "--preset", "smoke", "--out", str(tmp_path / "r"),
                       "--total-step", "3"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "usage:" not in captured.err, captured.err
    assert lines[0].startswith("gtrl train: error: unrecognized arguments: --total-step 3")
    assert "did you mean --total-steps?" in lines[0] and "see `gtrl train --help`" in lines[0]
    # argparse's own errors (a bad choice, a missing value) are one line too
    assert _exit_code(["eval", "--run", "r", "--randomize", "sometimes"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice" in err[0] and "gtrl eval --help" in err[0]
    assert _exit_code(["nosuchcommand"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gtrl: error:") and "gtrl --help" in err[0]
    # the flat --dr-* flags of older versions point to their randomisation group's flags
    for command, old, new in (("train", "--env.dr-hue", "--env.randomization.hue"),
                              ("render", "--dr-blur-p", "--randomization.blur-p")):
        assert _exit_code([command, "--out", str(tmp_path / "x"), old, "0.1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"did you mean {new}?" in err[0], err


def test_version_is_the_package_version(capsys, monkeypatch):
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    from importlib import metadata

    monkeypatch.setattr(metadata, "version", lambda name: want)
    assert _exit_code(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gtrl {want}"

    def not_installed(name):
        raise metadata.PackageNotFoundError(name)
    monkeypatch.setattr(metadata, "version", not_installed)     # a source tree: pyproject's
    assert cli.version() == want


def test_version_from_the_shell():
    proc = subprocess.run([sys.executable, "-m", "cli", "--version"], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.startswith("gtrl ") and not proc.stderr


# --- gtrl eval: tables, progress, policy files --------------------------------------------

def _result(path_length, success):
    from eval import protocol
    rows = [{"seed": s, "episodes": 2, "success": sc, "collision": 1 - sc, "timeout": 0.0,
             "return": -10.0, "path_length": p, "time_s": p} for s, (p, sc) in
            enumerate(zip(path_length, success))]
    return {"world": "lab", "num_seeds": len(rows), "episodes_per_seed": 2, "per_seed": rows,
            "summary": protocol.aggregate(rows)}


def test_eval_table_shows_a_dash_for_no_value():
    import math

    from eval import protocol
    table = protocol.format_table([_result([math.nan, 2.5], [0.0, 0.5]),
                                   _result([math.nan], [0.0])], ["a", "b"])
    assert "nan" not in table.lower()
    lines = table.splitlines()
    seed0 = next(line for line in lines if line.split()[:1] == ["0"])
    assert seed0.split()[-2:] == ["–", "–"] and seed0.split()[1] == "0.00"
    assert len(seed0) == len(lines[1])                            # columns stay aligned
    mean_b = [line for line in lines if line.split()[:1] == ["mean"]][1]
    assert mean_b.split()[-2:] == ["–", "–"]


def test_evaluation_batches_report_progress_without_the_padding():
    import jax.numpy as jnp
    import numpy as np

    from eval import protocol
    calls = []
    keys = jnp.arange(2 * 600).reshape(600, 2).astype(jnp.uint32)
    out = protocol.run_in_batches(lambda k: {"k": k[:, 0]}, keys, 256, calls.append)
    assert calls == [256, 256, 88]
    np.testing.assert_array_equal(out["k"], np.asarray(keys[:, 0]))
    assert protocol.batch_size(1000) == protocol.CPU_BATCH and protocol.batch_size(6) == 6


def test_eval_refuses_a_file_of_random_bytes(tmp_path, capsys):
    bad = tmp_path / "policy.npz"
    bad.write_bytes(bytes(range(256)) * 8)
    assert cli.main(["eval", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is not a gtrl policy file" in err
    assert "pickle" not in err
    from gtrl_jax.runtime import inference        # the robot's loader says the same
    with pytest.raises(ValueError, match="is not a gtrl policy file") as info:
        inference.load(bad)
    assert "pickle" not in str(info.value)


@pytest.mark.parametrize("argv,message", [
    ([], "give one of a policy file, a run folder, --run or --checkpoint"),
    (["{tmp}", "--run", "{tmp}"], "got POLICY_OR_RUN and --run"),
    (["{tmp}/missing.npz"], "does not exist"),
    (["{tmp}", "--preset", "smoke"], "--preset is for a policy file"),
])
def test_eval_source_errors(argv, message, tmp_path, capsys):
    assert cli.main(["eval", *[a.format(tmp=tmp_path) for a in argv]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


@pytest.mark.slow
def test_eval_of_an_exported_policy_file_equals_its_run_folder(smoke_run_dir, tmp_path, capsys):
    """`gtrl eval POLICY.npz` meets the fixed evaluation set of the run it came from: the
    exported agent scores what the run folder's evaluation of that agent scores."""
    import json

    run_dir = smoke_run_dir["dir"]
    policy = tmp_path / "policy.npz"
    assert cli.main(["export", "--run", str(run_dir), "--seed", "1", "--out", str(policy)]) == 0
    capsys.readouterr()
    run_json, file_json = tmp_path / "run.json", tmp_path / "file.json"
    assert cli.main(["eval", "--run", str(run_dir), "--agents", "1", "--eval-seeds", "3",
                     "--episodes", "4", "--json", str(run_json)]) == 0
    run_out = capsys.readouterr()
    assert "evaluating" in run_out.err and "12/12" in run_out.err        # the progress bar
    assert cli.main(["eval", str(policy), "--preset", "smoke", "--eval-seeds", "3",
                     "--episodes", "4", "--json", str(file_json), "--no-progress"]) == 0
    file_out = capsys.readouterr()
    assert "evaluating" not in file_out.err and "nan" not in file_out.out
    ran, read = (json.loads(p.read_text())["agents"] for p in (run_json, file_json))
    assert len(read) == 1 and read[0]["policy_file"] == str(policy)
    for key in ("per_seed", "start_pose", "goal_xy", "world", "summary"):
        assert read[0][key] == ran[0][key], key
    # the same table, under the file's label
    assert file_out.out.splitlines()[1:6] == run_out.out.splitlines()[1:6]
    # the default JSON lands beside the policy file; a run folder is a source too
    same = ["--eval-seeds", "3", "--episodes", "4", "--no-progress"]    # (compiled already)
    assert cli.main(["eval", str(policy), "--preset", "smoke", *same]) == 0
    assert json.loads((tmp_path / "policy_eval_open_room.json").read_text())["agents"][0][
        "per_seed"] == ran[0]["per_seed"]
    assert cli.main(["eval", str(run_dir), "--agents", "1", "--json", str(tmp_path / "p.json"),
                     *same]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["agents"] == ran
    # a preset whose camera differs from the file's is another policy's env
    assert cli.main(["eval", str(policy), "--preset", "demo", "--no-progress"]) == 2
    assert "reads other images" in capsys.readouterr().err


# --- gtrl render / video / collect: the small things -------------------------------------

def test_render_walk_reports_the_frames_it_drew(monkeypatch, tmp_path, capsys):
    import numpy as np
    from PIL import Image

    import envs.views

    def ended_early(world, config, count, seed, cols, scale, every):   # 7 of 8: ended at 33
        return Image.new("RGB", (8, 8)), np.zeros((7, 3))
    monkeypatch.setattr(envs.views, "walk_grid", ended_early)
    out = tmp_path / "walk.png"
    assert cli.main(["render", "--walk", "5", "--count", "8", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "(7 frames of" in said and "ended before step 35" in said and "8 frames" not in said


def test_a_world_file_without_free_space_is_named_by_its_file(tmp_path, capsys):
    import json
    world = tmp_path / "solid.json"
    world.write_text(json.dumps({"name": "internal_name", "bounds": {"xmin": 0, "ymin": 0,
                                 "xmax": 2, "ymax": 2},
                                 "boxes": [{"center": [1, 1], "half_size": [1, 1],
                                            "height": 1}]}))
    assert cli.main(["render", "--world", str(world), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"world file {world}" in err and "internal_name" not in err
    assert "can turn in place" in err


def test_video_mp4_without_ffmpeg_fails_before_any_episode(monkeypatch, tmp_path, capsys):
    import eval.video

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)       # the `video` extra absent
    def never(*a, **k):
        raise AssertionError("episodes were run before the output was checked")
    monkeypatch.setattr(eval.video, "episode_frames", never)
    assert cli.main(["video", "--run", str(tmp_path), "--out", str(tmp_path / "ep.mp4")]) == 2
    err = capsys.readouterr().err
    assert "imageio-ffmpeg" in err and "gtrl-jax[video]" in err


def test_an_empty_file_as_out_folder_is_called_a_file(tmp_path, capsys):
    from gtrl_common.errors import GTRLError
    from gtrl_common.folders import check_new_folder
    empty = tmp_path / "empty"
    empty.touch()
    assert cli.main(["collect", "--out", str(empty), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "is an empty file, not a folder" in err and "not empty" not in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").touch()
    with pytest.raises(GTRLError, match="already exists and is not empty"):
        check_new_folder(tmp_path / "full", "--out full")
    (tmp_path / "void").mkdir()
    assert check_new_folder(tmp_path / "void", "x") == tmp_path / "void"
    assert check_new_folder(tmp_path / "new", "x") == tmp_path / "new"


def test_study_force_and_set_may_be_repeated():
    from cli.main import build_parser
    args = build_parser().parse_args(["study", "--out", "x", "--force", "attention",
                                      "--force", "perturbation", "boxplot",
                                      "--set", "seeds=2", "--set", "total_steps=100"])
    assert args.force == ["attention", "perturbation", "boxplot"]
    assert args.set == ["seeds=2", "total_steps=100"]
