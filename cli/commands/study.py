"""`gtrl study`: the paper's whole evaluation, stage by stage, into one folder with a report.

    gtrl study --scale demo --out runs/study-demo                 # the quick look on a CPU
    gtrl study --scale cpu --out runs/study-cpu                   # the faithful CPU study (hours)
    gtrl study --scale paper --out runs/study-paper --stages methods attention
    gtrl study --scale paper --out runs/study-paper --budget-minutes 9   # resumable parts
    gtrl study --scale demo --out runs/study-demo --force attention      # redo one stage
    gtrl study --scale paper --out runs/study-p20k --set total_steps=20000 --stages methods

Stages: methods, boxplot, attention, perturbation, complexity, ablation, generalisation, loop
(eval/study/). A finished stage is skipped on re-run; a killed study (or one stopped by its
--budget-minutes) continues where it stopped when the same command runs again. The folder
ends with report.md, report.html and results.json.
"""
from __future__ import annotations

from gtrl_common.errors import GTRLError

NAME = "study"
HELP = "Reproduce the paper's evaluation (curves, boxplot, attention, ablation, ...) with a report"


def add_arguments(parser) -> None:
    from eval.study import STAGE_ORDER
    from eval.study.scales import SCALES

    parser.add_argument("--scale", default="demo", choices=sorted(SCALES),
                        help="smoke (tests), demo (a 2-core CPU, ~30 min, the quick look), "
                             "cpu (the paper's model structure and >= 30 k SAC updates per "
                             "agent, both critic layouts: a 2-core CPU, hours), paper (a GPU)")
    parser.add_argument("--out", required=True, help="study folder (created, or continued)")
    parser.add_argument("--stages", nargs="+", default=list(STAGE_ORDER), metavar="STAGE",
                        help=f"stages to run, of {', '.join(STAGE_ORDER)}")
    parser.add_argument("--world", default="lab", help="training world of the methods")
    parser.add_argument("--force", nargs="+", action="extend", default=[], metavar="STAGE",
                        help="redo these stages even if they are finished (their evaluations "
                             "run again; training runs in OUT/runs are kept: delete one to "
                             "train it again); repeating the flag adds stages")
    parser.add_argument("--budget-minutes", type=float, default=None,
                        help="stop (with checkpoints) when this much time has passed; run the "
                             "same command again to continue (the paper scale's GPU calls)")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="FIELD=VALUE",
                        help="change the scale's sizes, e.g. --set total_steps=20000 seeds=3 "
                             "env.max_steps=150 (the report names every change)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from eval.study import run_study
    from eval.throughput import parse_override

    if args.budget_minutes is not None and not args.budget_minutes > 0:
        raise GTRLError("--budget-minutes must be > 0")
    res = run_study(args.scale, args.out, args.stages, args.world, args.force,
                    args.budget_minutes, progress=not args.no_progress,
                    overrides=dict(parse_override(item) for item in args.set))
    if res["incomplete"]:
        print(f"gtrl study: stopped in stage {res['incomplete']} at the time budget; run the "
              f"same command again to continue. Report so far: {res['report']}")
        return 3
    print(f"gtrl study: {len(res['done'])} stage(s) done; report: {res['report']}")
    return 0
