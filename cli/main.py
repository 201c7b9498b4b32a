"""`gtrl` command line: one subcommand per module in `cli/commands/`.

Each command module defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args)`, and
imports jax/mujoco only inside `run` so that `gtrl --help` is instant. Bad input raises
`GTRLError`, which becomes one `error:` line and exit status 2 — never a traceback; an I/O
failure (disk full, permissions) is one line and exit status 1. A flag argparse does not know
is one `error:` line too, with the command's `--help` as the hint (no usage dump), and flags
are never abbreviated (`--total-step` is not `--total-steps`).
"""
from __future__ import annotations

import argparse
import difflib
import importlib
import pathlib
import pkgutil
import sys

import cli.commands
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime.policy_file import PolicyFileError

DIST_NAME = "gtrl-jax"


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except None ('not given': config flags print their own default)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """argparse without prefix matching, whose errors are one line with a `--help` hint."""

    def __init__(self, *args, **kwargs):
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        hint = _did_you_mean(self, message)
        self.exit(2, f"{self.prog}: error: {message}{hint} (see `{self.prog} --help`)\n")


def _did_you_mean(parser: argparse.ArgumentParser, message: str) -> str:
    """'; did you mean --total-steps?' for an unrecognised flag close to a known one."""
    if not message.startswith("unrecognized arguments:"):
        return ""
    known = [s for a in parser._actions for s in a.option_strings]
    for word in message.split(":", 1)[1].split():
        if word.startswith("--"):
            flag = word.split("=", 1)[0]
            # the flat --dr-* flags of EnvConfig's randomisation became the group's flags
            grouped = flag.replace("--dr-", "--randomization.").replace(".dr-", ".randomization.")
            if grouped != flag and grouped in known:
                return f"; did you mean {grouped}? (the dr-* flags are now randomization.*)"
            # the flat SAC flags of TrainConfig (--actor-lr) became the sac group's
            if "--sac." + flag[2:] in known:
                return f"; did you mean --sac.{flag[2:]}? (the SAC flags are now sac.*)"
            close = difflib.get_close_matches(flag, known, n=1, cutoff=0.75)
            if close:
                return f"; did you mean {close[0]}?"
    return ""


def version() -> str:
    """The installed package's version; from a source tree without one, pyproject.toml's."""
    from importlib import metadata
    try:
        return metadata.version(DIST_NAME)
    except metadata.PackageNotFoundError:
        import tomllib
        pyproject = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
        try:
            return tomllib.loads(pyproject.read_text())["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"


def _command_modules():
    for info in sorted(pkgutil.iter_modules(cli.commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"cli.commands.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="gtrl", description="GTRL-JAX: goal-driven visual navigation with a "
        "Goal-guided Transformer and SAC on JAX/MJX.")
    parser.add_argument("--version", action="version", version=f"gtrl {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=Parser)
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP,
                           formatter_class=_HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(func=module.run, parser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)   # (a command may re-run itself)
    if unknown:                     # the subcommand's own error line, not the top-level one
        args.parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        if getattr(args, "func", None) is not None and args.command != "info":
            from train import compile_cache
            compile_cache.enable()
        result = args.func(args)
    except (GTRLError, PolicyFileError) as e:
        print(f"gtrl {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:            # disk full, permissions, ...: an I/O failure, exit 1
        print(f"gtrl {args.command}: error: I/O failure: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"gtrl {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
