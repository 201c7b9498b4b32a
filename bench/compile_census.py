"""Which XLA compiles a `gtrl` command pays for, and who asks for them (not a test).

Runs one `gtrl` command in this process with jax's compile log hooked: every finished XLA
compilation is charged to its program name and to the repository frames that called it (the
innermost three), then a table of the largest is printed and everything is written as JSON
(device, command, wall seconds, total compile seconds, one row per program and caller).
Programs compiled eagerly, one per shape (Flax initialisers outside jit, slicing jax arrays),
show up as many small rows from the same caller.

    python bench/compile_census.py --out bench/compile_census_smoke_study_zen5.json -- \\
        study --scale smoke --out /tmp/census_study --no-progress

Set GTRL_COMPILE_CACHE to an empty folder for a cold count: programs loaded from the
persistent cache are not compiled and do not appear.
"""
from __future__ import annotations

import argparse
import collections
import json
import logging
import pathlib
import re
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parents[1]
_DONE = re.compile(r"Finished XLA compilation of (.*) in ([0-9.]+) sec")


class _Census(logging.Handler):
    """Adds up the seconds of jax's 'Finished XLA compilation' records by (program, caller)."""

    def __init__(self):
        super().__init__()
        self.rows = collections.defaultdict(lambda: [0.0, 0])

    def emit(self, record):
        m = _DONE.search(record.getMessage())
        if not m:
            return
        root = str(ROOT) + "/"
        frames = [f for f in traceback.extract_stack()
                  if f.filename.startswith(root) and "/bench/" not in f.filename]
        caller = " < ".join(f"{f.filename[len(root):]}:{f.lineno}" for f in frames[::-1][:3])
        row = self.rows[(m.group(1), caller)]
        row[0] += float(m.group(2))
        row[1] += 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/compile_census.json", help="JSON report")
    p.add_argument("--top", type=int, default=25, help="rows printed")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the gtrl command's arguments")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the gtrl command after --, e.g. -- study --scale smoke --out DIR")

    import jax
    jax.config.update("jax_log_compiles", True)
    census = _Census()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
        log = logging.getLogger(name)      # counted here, not printed
        log.handlers = [census if name == "jax._src.dispatch" else logging.NullHandler()]
        log.propagate = False
    from cli.main import main as gtrl

    t0 = time.perf_counter()
    rc = gtrl(command)
    wall = time.perf_counter() - t0
    rows = sorted(({"program": k[0], "caller": k[1], "seconds": v[0], "compiles": v[1]}
                   for k, v in census.rows.items()), key=lambda r: -r["seconds"])
    total = sum(r["seconds"] for r in rows)
    print(f"{'compile s':>10}{'count':>7}  program  <-  caller (innermost first)")
    for r in rows[:args.top]:
        print(f"{r['seconds']:>10.1f}{r['compiles']:>7}  {r['program']}  <-  {r['caller']}")
    print(f"total: {total:.1f} s of XLA compilation in {sum(r['compiles'] for r in rows)} "
          f"programs; the command took {wall:.1f} s (exit {rc})")
    dev = jax.devices()[0]
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps({"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
                               "jax": jax.__version__, "command": command, "exit": rc,
                               "wall_s": wall, "compile_s": total, "rows": rows}, indent=1))
    tmp.replace(out)
    return rc


if __name__ == "__main__":
    sys.exit(main())
