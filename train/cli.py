"""`gtrl` command line: one subcommand per module in `train/commands/`.

Each command module defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args)`, and
imports jax/mujoco only inside `run` so that `gtrl --help` is instant. Bad input raises
`GTRLError`, which becomes one `error:` line and exit status 2 — never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import train.commands
from gtrl_common.errors import GTRLError


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except None ('not given': config flags print their own default)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def _command_modules():
    for info in sorted(pkgutil.iter_modules(train.commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"train.commands.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtrl", description="GTRL-JAX: goal-driven visual navigation with a "
        "Goal-guided Transformer and SAC on JAX/MJX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP,
                           formatter_class=_HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(func=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = args.func(args)
    except GTRLError as e:
        print(f"gtrl {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gtrl {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
