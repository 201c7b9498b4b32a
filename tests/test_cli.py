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
