"""`gtrl baseline`: the paper's classical baseline on the fixed evaluation set.

    gtrl baseline --planner dwa --world lab                      # 20 seeds x 50 episodes
    gtrl baseline --world office --eval-seeds 10 --episodes 20 --json office_dwa.json
    gtrl baseline --world lab --planner.laser-fov-deg 360 --planner.w-clearance 0.5

"dwa" is the MoveBase-style stack of envs/planner.py with the global map off: a simulated 2-D
laser, an 8 x 8 m rolling local costmap and a DWA local planner with in-place recovery. It
never uses the camera, so the env renders a 16 x 12 image by default (--env.image-width/height
change it; nothing the planner does depends on them). Prints the protocol's table (per
evaluation seed, then mean ± std) and writes JSON (default baseline_<planner>_<world>.json).
"""
from __future__ import annotations

import dataclasses
import pathlib
import time

from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError

NAME = "baseline"
HELP = ("Evaluate the classical baseline (MoveBase-style laser + local costmap + DWA, no "
        "global map) on the fixed evaluation set; the env renders 16 x 12 unless "
        "--env.image-width/height say otherwise (the planner never uses the camera)")

PLANNERS = ("dwa",)          # mirrors envs.planner.PLANNERS (kept here so --help needs no jax)


def add_arguments(parser) -> None:
    from envs.env_config import EnvConfig
    from envs.planner import PlannerConfig

    parser.add_argument("--planner", choices=PLANNERS, default="dwa", help="which classical planner")
    parser.add_argument("--world", default="lab",
                        help="world: lab, office, open_room, procedural:SEED or a JSON path")
    parser.add_argument("--eval-seeds", type=int, default=20, help="evaluation seeds")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per evaluation seed")
    parser.add_argument("--batch", type=int, default=250, help="episodes run in parallel per jit call")
    parser.add_argument("--json", default=None,
                        help="where to write the JSON results (default baseline_<planner>_<world>.json)")
    parser.add_argument("--paths", type=int, default=12,
                        help="episodes whose driven paths are kept in the JSON and drawn in the PNG")
    parser.add_argument("--fast-compile", action="store_true",
                        help="XLA optimisation level 0: quicker compiles, slower steps (tiny CPU runs)")
    dataclass_flags.add_arguments(parser, EnvConfig, prefix="env.")
    dataclass_flags.add_arguments(parser, PlannerConfig, prefix="planner.")


def run(args) -> int:
    if args.paths < 0:
        raise GTRLError(f"--paths must be >= 0, got {args.paths}")
    if args.eval_seeds < 1 or args.episodes < 1 or args.batch < 1:
        raise GTRLError(f"--eval-seeds, --episodes and --batch must be >= 1, got "
                        f"{args.eval_seeds}, {args.episodes}, {args.batch}")
    from envs.env_config import EnvConfig
    from envs.nav_env import make_env
    from envs.planner import DWAPlanner, PlannerConfig
    from eval import protocol
    from eval.planner_eval import evaluate_planner, planner_figure
    from gtrl_jax.compile_options import fast_compile_options

    env_over = {"image_width": 16, "image_height": 12}
    env_over.update(dataclass_flags.overrides(args, EnvConfig, prefix="env."))
    env_cfg = dataclass_flags.replace(EnvConfig(), **env_over)
    planner_cfg = PlannerConfig(**dataclass_flags.overrides(args, PlannerConfig, prefix="planner."))
    json_path = pathlib.Path(args.json or f"baseline_{args.planner}_{pathlib.Path(str(args.world)).stem}.json")
    if json_path.parent != pathlib.Path("") and not json_path.parent.is_dir():
        raise GTRLError(f"--json {json_path}: the folder {json_path.parent} does not exist")
    env = make_env(args.world, env_cfg)
    planner = DWAPlanner(env, planner_cfg)
    t0 = time.perf_counter()
    res = evaluate_planner(env, planner, args.world, args.eval_seeds, args.episodes, args.batch,
                           fast_compile_options(args.fast_compile), keep_paths=args.paths)
    seconds = time.perf_counter() - t0
    res.update(planner=args.planner, planner_config=dataclasses.asdict(planner_cfg),
               env=dataclasses.asdict(env_cfg), seconds=round(seconds, 2))
    label = (f"{args.planner} planner (laser {planner_cfg.laser_beams} beams / "
             f"{planner_cfg.laser_fov_deg:g} deg, {planner_cfg.costmap_size:g} m local costmap, "
             f"no global map)")
    print(protocol.format_table([res], [label]))
    protocol.write_json(json_path, res)
    figure = json_path.with_suffix(".png")
    planner_figure(env, planner, res, figure)
    print(f"gtrl baseline: wrote {json_path} and {figure} ({seconds:.1f} s)")
    return 0
