"""`gtrl` command line: one subcommand per module in `cli/commands/`.

Each command module defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args)`, and
imports jax/mujoco only inside `run` so that `gtrl --help` is instant. Bad input raises
`GTRLError`, which becomes one `error:` line and exit status 2 — never a traceback; an I/O
failure (disk full, permissions) is one line and exit status 1.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import cli.commands
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime.policy_file import PolicyFileError


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except None ('not given': config flags print their own default)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def _command_modules():
    for info in sorted(pkgutil.iter_modules(cli.commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"cli.commands.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtrl", description="GTRL-JAX: goal-driven visual navigation with a "
        "Goal-guided Transformer and SAC on JAX/MJX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP,
                           formatter_class=_HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(func=module.run, parser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)   # (a command may re-run itself)
    if unknown:                     # the subcommand's own usage, not the top-level one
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
