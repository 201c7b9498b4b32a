"""The paper's evaluation as one program: `gtrl study --scale smoke|demo|cpu|paper --out DIR`.

Stages (each cached in DIR/<stage>/result.json; a finished stage is skipped on re-run, a killed
study resumes where it stopped, its training runs through their own resume):
  methods        learning curves of GoT-SAC, ViT-SAC, ConvNet-SAC and GTRL (collect -> pretrain
                 -> SAC from the pre-trained GoT) under every critic layout of the scale, the
                 same env steps; AUC, steps to 50 / 80 %, training efficiency beside the
                 paper's +129 % / +86 %; SAC updates per agent and the temperature alpha
  boxplot        every final policy (+ MultiModal CIL, the expert, the planner baseline when the
                 project has one) on the fixed evaluation set; success boxplot and outcome table
  attention      readout attention, rollout, flow on fixed scenes; Gini / Shannon-Wiener indices
  perturbation   GoT-SAC with its attention weights above 0.995 replaced (average, 10 %)
  complexity     MACs, FLOPs, parameters, inference ms, training time per 100 k env steps
  ablation       GTRL curves for heads x blocks
  generalisation the lab-trained policies in the unseen office and procedural worlds
  loop           the four-goal loop in the office (distance, time, success, engagements)
Then DIR/report.md, DIR/report.html (self-contained) and DIR/results.json.
"""
from __future__ import annotations

import os
import pathlib
import platform
import subprocess
import sys
import time

from eval.study.core import read_json, release_compiled, StageIncomplete, Study, write_json
from eval.study.scales import overrides_of, scale as get_scale
from gtrl_common.errors import GTRLError
from gtrl_common.machine import cpu_model

STAGE_ORDER = ("methods", "boxplot", "attention", "perturbation", "complexity", "ablation",
               "generalisation", "loop")


def run_study(scale: str, out, stages=STAGE_ORDER, world: str = "lab", force=(),
              budget_minutes: float | None = None, progress: bool = True, log=print,
              overrides: dict | None = None) -> dict:
    """Run (or continue) the study; returns {"done": [...], "incomplete": stage or None,
    "report": path}. `overrides` change the scale's sizes ({"total_steps": 20000}; the report
    names them). GTRLError for bad input (unknown stage/scale/setting, another study's folder)."""
    from eval.study import report as report_lib  # start-up: gtrl --help imports this module
    from eval.study.stages import STAGES

    unknown = sorted(set(stages) - set(STAGES)) + sorted(set(force) - set(STAGES))
    if unknown:
        raise GTRLError(f"unknown stage(s) {unknown}; the stages are {list(STAGE_ORDER)}")
    deadline = None if budget_minutes is None else time.monotonic() + 60 * budget_minutes
    study = Study(pathlib.Path(out), get_scale(scale, overrides), world, progress, deadline)
    study.base_config()                 # a bad --set names its field before the folder is made
    study.open()
    done, incomplete = [], None
    for stage in [s for s in STAGE_ORDER if s in stages]:
        path = study.out / stage / "result.json"
        if path.is_file() and stage not in force:
            log(f"gtrl study: {stage}: done already ({path})")
            done.append(stage)
            continue
        if deadline is not None and time.monotonic() > deadline:
            incomplete = stage
            break
        if stage in force:
            forget_evaluations(study.out / stage)
        log(f"gtrl study: {stage} ...")
        t0 = time.perf_counter()
        try:
            result = STAGES[stage](study)
        except StageIncomplete as e:
            release_compiled()
            log(f"gtrl study: {stage}: stopped at the time budget ({e}); run the same command "
                f"again to continue")
            incomplete = stage
            break
        release_compiled()                 # the next stage compiles its own programs
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        write_json(path, result)
        log(f"gtrl study: {stage}: done in {result['wall_s']} s")
        done.append(stage)
    results = {s: read_json(study.out / s / "result.json") for s in STAGE_ORDER
               if (study.out / s / "result.json").is_file()}
    from eval.study import design  # start-up: gtrl --help imports this module
    meta = {"command": _command_line(), "commit": _git_commit(), "machine": _machine(),
            "scale": scale, "world": world, "overrides": overrides_of(study.scale),
            "design": design.describe(study)}
    write_json(study.out / "results.json", {"meta": meta, "stages": results})
    report = report_lib.write_report(study, results, meta)
    return {"done": done, "incomplete": incomplete, "report": str(report)}


def forget_evaluations(stage_dir) -> list[str]:
    """Delete a stage's kept per-policy evaluations (eval_*.json, which a stopped stage
    re-uses), so that a forced stage evaluates again; its result.json stays until the new one
    replaces it. Training runs (DIR/runs) are not touched. Returns the names deleted."""
    gone = []
    for path in sorted(pathlib.Path(stage_dir).glob("eval_*.json")):
        path.unlink()
        gone.append(path.name)
    return gone


def _command_line() -> str:
    """The command as a user would type it (`gtrl study ...` when run through the CLI)."""
    name = pathlib.Path(sys.argv[0]).name
    prog = "gtrl" if name in ("gtrl", "cli.py", "__main__.py") and "study" in sys.argv else name
    return " ".join([prog, *sys.argv[1:]])


def _git_commit() -> str:
    try:
        root = pathlib.Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _machine() -> dict:
    import jax  # start-up: gtrl --help imports this module
    dev = jax.devices()[0]
    return {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
            "devices": jax.device_count(), "cpu": platform.processor() or platform.machine(),
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "python": platform.python_version()}


__all__ = ["run_study", "STAGE_ORDER", "forget_evaluations"]
