"""The three scales of the study: what each stage trains and evaluates, and how much.

- smoke: every stage in minutes on a CPU, for the tests (tiny images and models, a few hundred
  env steps): it checks the machinery, not the science. Its generalisation stage evaluates in
  the training world itself, on the boxplot's set, so it reads the boxplot's evaluations
  (another world compiles every policy again). Its programs compile quickly and run slowly
  (gtrl_jax/compile_options.py).
- demo: the whole study on a 2-core CPU in under half an hour, the quick look: the demo preset's
  32x24 camera and small models (its ConvNet sized to the transformers' parameter count),
  1-3 m goals in the lab, 3 seeds, 10 k env steps per agent (1.2 k SAC updates: early learning
  only).
  Both CPU scales train two runs at a time (one's compile and Python overlap the other's
  steps: 1.3x on two cores); the numbers are the same as one at a time.
- cpu: the paper's algorithm and model structure at a size a 2-core CPU trains in hours:
  64x48 images (8x6 px patches of an 8x8 grid), a 2-block 4-head GoT with the goal token at
  position 0, a ViT-SAC that differs from it only in its class-token readout and goal concat,
  a ConvNet within 2x of their parameter counts, the paper's batch 32 at its replay ratio
  (32 sampled transitions per env step) for >= 30 k SAC updates per agent, goals 1-8 m with
  lambda = 10 m (d-hat 0.1-0.8, the office loop's legs inside), every SAC method under both
  critic layouts. What it relaxes to fit is in its `relaxed` field (and the report).
- paper: 160x120 RGB x 4 frames, the paper's models and hyper-parameters, 5 seeds x 100 k env
  steps per method, on a GPU (each stage split to fit the device's 10-minute calls).
A result at one scale is reported as that scale's, never as another's.
"""
from __future__ import annotations

import dataclasses

from eval.study.core import METHODS
from gtrl_common.errors import GTRLError
from train.train_config import legacy_overrides


@dataclasses.dataclass(frozen=True)
class StudyScale:
    """Sizes of every stage of `gtrl study` at one scale."""

    name: str
    """smoke | demo | cpu | paper."""
    preset: str
    """Training preset the methods start from (train/train_config.py)."""
    seeds: int
    """Training seeds (agents) per method (paper: 5)."""
    total_steps: int
    """Env steps per agent and method (paper: 100 k)."""
    parallel_methods: int = 1
    """Methods (and ablation runs) trained at once, in threads of one process: their compiles
    and pre-training overlap the others' training (each run's replay must fit beside the others')."""
    env: dict = dataclasses.field(default_factory=dict)
    """EnvConfig overrides on top of the preset's (near goals at demo scale, ...)."""
    train: dict = dataclasses.field(default_factory=dict)
    """TrainConfig overrides on top of the preset's (e.g. checkpoint_every, sac.tau)."""
    model: dict = dataclasses.field(default_factory=dict)
    """ModelConfig overrides on top of the preset's (the methods' encoders are set per method)."""
    demo_episodes: int = 200
    """Expert demonstrations for pre-training (paper: 200 human trajectories)."""
    pretrain_epochs: int = 100
    """Maximum pre-training epochs (early stopping on validation RMSE)."""
    eval_seeds: int = 20
    """Evaluation seeds of the boxplot (paper: 20)."""
    eval_episodes: int = 50
    """Episodes per evaluation seed (paper: 50)."""
    attention_episodes: int = 3
    """Evaluation episodes whose frames the Gini / Shannon indices average (paper: 3)."""
    perturb_seeds: int = 20
    """Further evaluation seeds of the perturbation stage (paper: 20 x 50)."""
    perturb_episodes: int = 50
    """Episodes per perturbation seed."""
    perturb_modes: tuple[str, ...] = ("none", "average", "scale")
    """Perturbations evaluated (the paper's: none, moving average, 10 %)."""
    ablation_heads: tuple[int, ...] = (4, 8, 16)
    """Attention heads of the ablation grid (paper: 4, 8, 16)."""
    ablation_blocks: tuple[int, ...] = (2, 4, 8)
    """Transformer blocks of the ablation grid (paper: 2, 4, 8)."""
    ablation_steps: int = 100_000
    """Env steps of each ablation run."""
    ablation_seeds: int = 1
    """Seeds per ablation combination (paper: one)."""
    general_worlds: tuple[str, ...] = ("office", "procedural:1", "procedural:2", "procedural:3",
                                       "procedural:4", "procedural:5")
    """Worlds the lab-trained policies are evaluated in, unchanged."""
    general_seeds: int = 20
    """Evaluation seeds per generalisation world."""
    general_episodes: int = 50
    """Episodes per generalisation seed."""
    loop_repetitions: int = 10
    """Repetitions of the four-goal loop (paper: a real-robot loop)."""
    timing_calls: int = 200
    """Calls timed per inference measurement of the complexity stage."""
    planner: dict = dataclasses.field(default_factory=dict)
    """PlannerConfig overrides of the DWA baseline (none: the documented defaults)."""
    layouts: tuple[str, ...] = ("shared",)
    """Critic layouts every SAC method trains under (ModelConfig.critic_layout: shared = the
    paper's text, separate = the authors' code); the first is the one later stages read."""
    method_seeds: dict = dataclasses.field(default_factory=dict)
    """{method: seeds} for methods that train fewer (or more) seeds than `seeds`."""
    relaxed: tuple[str, ...] = ()
    """What this scale relaxes from the paper and why (the report lists it)."""

    def __post_init__(self):
        if not self.layouts or len(set(self.layouts)) != len(self.layouts) or \
                any(l not in ("shared", "separate") for l in self.layouts):
            raise GTRLError(f"study layouts must be distinct values of 'shared' / 'separate', "
                            f"got {self.layouts!r}")
        for name, n in self.method_seeds.items():
            if name not in METHODS or not isinstance(n, int) or isinstance(n, bool) or n < 1:
                raise GTRLError(f"method_seeds: expected {{method: seeds >= 1}} with a method "
                                f"of {list(METHODS)}, got {name!r}: {n!r}")

    def seeds_of(self, name: str) -> int:
        """Training seeds of one of METHODS (method_seeds, else seeds)."""
        return int(self.method_seeds.get(name, self.seeds))


_TINY = dict(grid=(4, 4), dim=8, blocks=1, heads=1, head_dim=8, mlp_dim=16,
             actor_hidden=(16, 16), critic_hidden=(16, 8), conv_channels=(4, 8), conv_kernel=3,
             goal_embed_dim=8)
NEAR_GOALS = dict(goal_min_distance=1.0, goal_max_distance=3.0)
# What the cpu scale gives up against the paper to train on a CPU, in the order of
# what to keep (the GoT structure and >= 30 k updates first; GoT-SAC vs ViT-SAC under both
# layouts with 5 seeds next; then the other methods; the ablation last).
CPU_RELAXED = (
    "images 64x48 grey (the authors' code's grey, not the paper's 160x120 RGB): 8x6 px "
    "patches of the paper's 8x8 grid",
    "transformer width D = 16, 4 heads x 4, MLP 64 (paper code: D = 32, 4 heads x 64, MLP "
    "2048): the structure (8x8 grid, 2 blocks, 4 heads, goal token at position 0) is kept",
    "ConvNet 2 convs (8, 32), kernel 5, stride 3 (code: 16/64/256, k5 s2), sized to the "
    "transformers' parameter count; the separate critic uses the same ConvNet",
    "30,720 SAC updates (= env steps) per agent at batch 32, not 100 k",
    "shared layout with 2 encoder passes per update (SACConfig.two_encoder_passes: the "
    "next action from the target encoder's latent of s', the actor loss on the critic's "
    "latent of s): 1.9x fewer CPU seconds per update than 4 passes",
    "goals 1-8 m with lambda = 10 m (code: >= 6 m, lambda = 15 m) and 150 steps per episode "
    "(paper: 200)",
    "ConvNet-SAC and GTRL 2 seeds per layout (GoT-SAC and ViT-SAC 5)",
    "evaluation 10 seeds x 20 episodes (paper: 20 x 50); generalisation in the office and "
    "2 procedural worlds",
    "ablation: GTRL with 4/8 heads x 2/4 blocks, 1 seed x 4,096 updates each (paper: "
    "3 x 3 combinations, full runs): early learning only",
    "the 150-minute budget: the study takes about 3 h 40 min on 2 cores, 3 h 10 min of it "
    "training (GoT-SAC's 5 seeds x 30,720 updates train in 61 min in the shared layout and "
    "100 min in the separate one, side by side; the 8x8 grid's 65 x 65 attention with 4-wide "
    "heads is most of an update); it runs in pieces with --budget-minutes (it resumes), "
    "GoT-SAC and ViT-SAC under both layouts first",
)

SCALES = {
    "smoke": StudyScale(
        name="smoke", preset="smoke", seeds=2, total_steps=200, parallel_methods=2,
        env=dict(image_width=16, image_height=12, max_steps=30, **NEAR_GOALS),
        demo_episodes=8, pretrain_epochs=3, eval_seeds=2, eval_episodes=4,
        attention_episodes=2, perturb_seeds=2, perturb_episodes=3,
        perturb_modes=("none", "scale"), ablation_heads=(1, 2),
        ablation_blocks=(1,), ablation_steps=200, ablation_seeds=2,
        general_worlds=("lab",), general_seeds=2, general_episodes=4, loop_repetitions=2,
        timing_calls=20, layouts=("shared", "separate"),
        # a smaller planner program (straight-line goal metric, no scan memory, fewer beams and
        # arcs): the smoke study checks the plumbing; tests/test_planner.py the default planner
        planner=dict(goal_metric="euclidean", memory_scans=0, laser_beams=90, v_samples=3,
                     omega_samples=5)),
    "demo": StudyScale(
        name="demo", preset="demo", seeds=3, total_steps=10_240, parallel_methods=2,
        env=dict(image_width=32, image_height=24, max_steps=60, **NEAR_GOALS),
        demo_episodes=200, pretrain_epochs=40, eval_seeds=20, eval_episodes=50,
        # the ConvNet sized so that every encoder's parameter count is within 2x of the
        # others' (eval/study/design.py): 11.0 k against GoT 12.8 k and ViT 12.8 k
        model=dict(conv_channels=(16, 64), conv_kernel=3),
        perturb_seeds=20, perturb_episodes=20, ablation_heads=(2, 4, 8),
        ablation_blocks=(1, 2, 4), ablation_steps=6_144, general_seeds=10,
        general_episodes=20, loop_repetitions=10),
    "cpu": StudyScale(
        name="cpu", preset="paper", seeds=5, total_steps=30_720, parallel_methods=2,
        env=dict(image_width=64, image_height=48, channels=1, max_steps=150, lambda_goal=10.0,
                 goal_min_distance=1.0, goal_max_distance=8.0),
        train=dict(num_envs=8, updates_per_step=8, chunk_steps=1_024, checkpoint_every=2,
                   keep_checkpoints=2, **{"sac.two_encoder_passes": True}),
        model=dict(grid=(8, 8), dim=16, blocks=2, heads=4, head_dim=4, mlp_dim=64,
                   goal_embed_dim=16, conv_channels=(8, 32), conv_kernel=5, conv_stride=3),
        layouts=("shared", "separate"), method_seeds={"convnet_sac": 2, "gtrl": 2},
        demo_episodes=200, pretrain_epochs=40, eval_seeds=10, eval_episodes=20,
        perturb_seeds=10, perturb_episodes=20, ablation_heads=(4, 8),
        ablation_blocks=(2, 4), ablation_steps=4_096, general_worlds=("office", "procedural:1",
                                                                      "procedural:2"),
        general_seeds=5, general_episodes=20, loop_repetitions=10,
        relaxed=CPU_RELAXED),
    "paper": StudyScale(name="paper", preset="paper", seeds=5, total_steps=100_000),
}


_DICTS = ("env", "train", "model", "planner", "method_seeds")   # StudyScale fields that hold overrides


def scale(name: str, overrides: dict | None = None) -> StudyScale:
    """The named scale with `overrides` ({field: value}; `env.F`, `train.F`, `model.F`,
    `planner.F` set one key of those dicts, F dotted for a nested group such as
    `env.randomization.hue` or `train.sac.actor_lr`; a SAC field's older flat name,
    `train.actor_lr`, is taken as that), GTRLError naming the valid names and fields otherwise."""
    if name not in SCALES:
        raise GTRLError(f"unknown study scale {name!r}; choose one of {sorted(SCALES)}")
    base = SCALES[name]
    changes, fields = {}, {f.name: f for f in dataclasses.fields(StudyScale)}
    for key, value in (overrides or {}).items():
        group, _, field = key.partition(".")
        if field and group in _DICTS:    # (a JSON / command-line list is a config tuple)
            value = tuple(value) if isinstance(value, list) else value
            changes[group] = {**changes.get(group, getattr(base, group)), field: value}
            if group == "train":
                changes[group] = legacy_overrides(changes[group])
            continue
        if field or key not in fields or key == "name":
            raise GTRLError(f"unknown study setting {key!r}; settable: "
                            f"{sorted(set(fields) - {'name'} - set(_DICTS))} and "
                            f"{' / '.join(g + '.FIELD' for g in _DICTS)}")
        default = getattr(base, key)
        if isinstance(default, tuple):
            value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
        elif isinstance(default, int) and not isinstance(value, int) or \
                isinstance(default, str) and not isinstance(value, str):
            raise GTRLError(f"study setting {key}={value!r}: expected {type(default).__name__}")
        changes[key] = value
    return dataclasses.replace(base, **changes)


def overrides_of(sc: StudyScale) -> dict:
    """{field: value} where `sc` differs from its named scale (empty for the scale as shipped)."""
    base = SCALES[sc.name]
    return {f.name: getattr(sc, f.name) for f in dataclasses.fields(sc)
            if getattr(sc, f.name) != getattr(base, f.name)}


__all__ = ["StudyScale", "SCALES", "scale", "overrides_of"]
