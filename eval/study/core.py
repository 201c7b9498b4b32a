"""The study's shared state: its folder, its scale, the methods' configs and the runs behind them.

Layout of a study folder DIR:
    study.json            scale, world and the resolved settings (a re-run must match them)
    demos/                expert demonstrations (train.demonstrations)
    pretrain/<name>/      imitation pre-training outputs (policy.npz / cil.npz)
    runs/<layout>/<name>/ training run folders (train.run; resumed when a study is re-run), one
                          per critic layout of the scale (StudyScale.layouts) and method;
                          runs/<layout>/<name>/policies/ holds every agent's exported policy
                          (agent_<i>.npz + manifest.json): the stages after training read
                          those, so a folder without the runs' checkpoints still resumes
    <stage>/result.json   a finished stage (written last, atomically): it is skipped on re-run
    <stage>/*.png         the stage's figures
    report.md, report.html, results.json
"""
from __future__ import annotations

import dataclasses
import gc
import json
import pathlib
import shutil
import threading

from envs.env_config import legacy_overrides
from envs.expert import Expert
from envs.planner import DWAPlanner, PlannerConfig
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from train import pretrain as pt, train_config as tc

_COLLECTING = threading.Lock()   # Study.demos: collected by one thread, loaded by all

METHODS = ("got_sac", "vit_sac", "convnet_sac", "gtrl")
LABELS = {"got_sac": "GoT-SAC", "vit_sac": "ViT-SAC", "convnet_sac": "ConvNet-SAC",
          "gtrl": "GTRL (pre-trained GoT + SAC)", "cil": "MultiModal CIL", "dwa": "DWA planner",
          "expert": "privileged expert"}
ENCODER = {"got_sac": "got", "vit_sac": "vit", "convnet_sac": "convnet", "gtrl": "got"}
LAYOUT_LABELS = {"shared": "shared critic (paper text: Q heads on the actor encoder's latent)",
                 "separate": "separate ConvNet critic (authors' code)"}
POLICIES = "policies"           # a run folder's exported policies (Study.trained)


class StageIncomplete(Exception):
    """A stage stopped at the study's time budget; the next run of the study continues it."""


@dataclasses.dataclass
class Study:
    """One study folder at one scale (see the module docstring)."""
    out: pathlib.Path
    scale: object                   # eval.study.scales.StudyScale
    world: str = "lab"
    progress: bool = True
    deadline: float | None = None   # time.monotonic() after which training runs stop and save

    # ---- folder --------------------------------------------------------------------------
    def settings(self) -> dict:
        return {"scale": self.scale.name, "world": self.world,
                "sizes": dataclasses.asdict(self.scale)}

    def open(self) -> None:
        """Create the folder, or check that it holds this same study (never mix two)."""
        path = self.out / "study.json"
        if path.is_file():
            try:
                saved = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise GTRLError(f"{path} is unreadable ({e}); choose a new study folder") from None
            mine = json.loads(json.dumps(self.settings()))
            # a field added to StudyScale since the folder was made counts at its default
            defaults = json.loads(json.dumps(_field_defaults(type(self.scale))))
            if isinstance(saved.get("sizes"), dict):
                saved["sizes"] = {**{k: v for k, v in defaults.items() if k not in saved["sizes"]},
                                  **saved["sizes"]}
                if isinstance(saved["sizes"].get("env"), dict):   # flat dr_* of older folders
                    saved["sizes"]["env"] = legacy_overrides(saved["sizes"]["env"])
                if isinstance(saved["sizes"].get("train"), dict):  # flat actor_lr etc. of older
                    saved["sizes"]["train"] = tc.legacy_overrides(saved["sizes"]["train"])
                for settings in (saved, mine):  # how the runs are scheduled and described,
                    settings["sizes"].pop("parallel_methods", None)    # not what they are
                    settings["sizes"].pop("relaxed", None)
            if saved != mine:
                diff = [k for k in mine if saved.get(k) != mine[k]]
                raise GTRLError(f"{self.out} holds another study ({', '.join(diff)} differ: "
                                f"{ {k: saved.get(k) for k in diff if k != 'sizes'} }); choose a "
                                f"new folder for this one")
            return
        if self.out.exists() and any(self.out.iterdir()):
            raise GTRLError(f"{self.out} exists and is not a study folder; choose a new folder")
        self.out.mkdir(parents=True, exist_ok=True)
        write_json(path, self.settings())

    def stage_dir(self, stage: str) -> pathlib.Path:
        d = self.out / stage
        d.mkdir(parents=True, exist_ok=True)
        return d

    # ---- configs ---------------------------------------------------------------------------
    def base_config(self, **train):
        """The scale's TrainConfig in the study's world (the GoT-SAC method's)."""
        fields = {"world": self.world, "seeds": self.scale.seeds,
                  "total_steps": self.scale.total_steps, "progress": self.progress,
                  **self.scale.train, **train}
        return tc.build(tc.preset(self.scale.preset), fields, self.scale.env, self.scale.model)

    @property
    def layouts(self) -> tuple[str, ...]:
        """The critic layouts every SAC method trains under; the first is the one the stages
        after `methods` read."""
        return tuple(self.scale.layouts)

    def seeds_of(self, name: str) -> int:
        """Training seeds of a method (StudyScale.method_seeds, else StudyScale.seeds)."""
        return self.scale.seeds_of(name)

    def method_config(self, name: str, layout: str | None = None, **model):
        """The TrainConfig of one of METHODS under a critic layout (default: the first)."""
        cfg = self.base_config(seeds=self.seeds_of(name))
        model.setdefault("critic_layout", layout or self.layouts[0])
        cfg = dataclass_flags.replace(cfg, model=dataclass_flags.replace(
            cfg.model, encoder=ENCODER[name], **model))
        return tc.hot_start(cfg, {}) if name == "gtrl" else cfg

    @property
    def jit_options(self) -> dict:
        """jax.jit options of the study's evaluations: the preset's fast compile (smoke)."""
        # start-up: gtrl --help imports this module
        from gtrl_jax.compile_options import fast_compile_options
        return fast_compile_options(self.base_config().fast_compile)

    def planner(self, env):
        """The DWA baseline (envs/planner.py) with the scale's PlannerConfig overrides."""
        return DWAPlanner(env, PlannerConfig(**self.scale.planner))

    # ---- data and runs -------------------------------------------------------------------
    def demos(self):
        """The expert demonstrations of the study's world (collected once, also when runs
        training in threads ask for them at the same time)."""
        from envs import make_env  # start-up: gtrl --help imports this module
        from train import demonstrations

        folder = self.out / "demos"
        with _COLLECTING:
            if not (folder / "manifest.json").is_file():
                cfg = self.base_config()
                env = make_env(self.world, cfg.env)
                frames, goal, action, start, stats = demonstrations.collect(
                    env, Expert(env), self.world, self.scale.demo_episodes, seed=0,
                    batch=min(100, self.scale.demo_episodes))
                demonstrations.save(folder, frames, goal, action, start,
                                    {"world": self.world, "seed": 0,
                                     "count": self.scale.demo_episodes,
                                     "env": dataclasses.asdict(cfg.env), "collection": stats})
        return demonstrations.load(folder)

    def pretrained(self, name: str, kind: str, model_cfg) -> pathlib.Path:
        """Imitation pre-training of `kind` (got/vit/convnet/cil) with `model_cfg`, once."""
        folder = self.out / "pretrain" / name
        policy = folder / ("cil.npz" if kind == "cil" else "policy.npz")
        if not policy.is_file():
            if folder.exists():            # an interrupted pre-training: it is cheap to redo
                shutil.rmtree(folder)
            cfg = pt.PretrainConfig(epochs=self.scale.pretrain_epochs,
                                    patience=max(3, self.scale.pretrain_epochs // 8))
            pt.pretrain(self.demos(), model_cfg, cfg, folder, kind=kind, log=lambda *_: None)
        return policy

    def trained(self, name: str, cfg, init_path=None) -> pathlib.Path:
        """The run folder of `name`, trained to cfg.total_steps (resumed where it stopped).
        Raises StageIncomplete when the study's time budget ran out first."""
        from train import run as run_lib  # start-up: gtrl --help imports this module
        from train.checkpoint import finished_checkpoints

        run_dir = self.out / "runs" / name
        if exported(run_dir, cfg):          # finished (its checkpoints may be gone)
            return run_dir
        done = finished_checkpoints(run_dir)
        if done and max(done) + 1 >= cfg.num_chunks:
            export_policies(run_dir)
            return run_dir
        resume = bool(done)
        if run_dir.exists() and not resume and not run_lib.restartable(run_dir):
            shutil.rmtree(run_dir)          # chunks logged before a kill -9, no checkpoint
        summary = run_lib.train(cfg, run_dir, resume=resume, init_path=None if resume else init_path,
                                preset=self.scale.preset, deadline=self.deadline)
        if threading.current_thread() is threading.main_thread():
            release_compiled()          # (in a worker thread the others may still be using
                                        # theirs: stages._in_threads lets go after each batch)
        if summary and "stopped_by" in summary:
            raise StageIncomplete(f"training {name} stopped at chunk {summary['chunk']} "
                                  f"({summary['stopped_by']})")
        export_policies(run_dir)
        return run_dir

    def method_run(self, name: str, layout: str | None = None) -> pathlib.Path:
        """The trained run of one of METHODS under a critic layout (default: the first of
        the scale's), in runs/<layout>/<name> (GTRL pre-trains its GoT first)."""
        layout = layout or self.layouts[0]
        cfg = self.method_config(name, layout)
        init = self.pretrained("got", "got", cfg.model) if name == "gtrl" else None
        return self.trained(f"{layout}/{name}", cfg, init)


def seeds_text(scale) -> str:
    """'5 seeds per method', or each method's count where they differ ('seeds: GoT-SAC 5, ...')
    of a StudyScale."""
    counts = {m: scale.seeds_of(m) for m in METHODS}
    if len(set(counts.values())) == 1:
        return f"{counts[METHODS[0]]} seeds per method"
    return "seeds: " + ", ".join(f"{LABELS[m].split(' (')[0]} {n}" for m, n in counts.items())


def release_compiled() -> None:
    """Drop every compiled program this process holds: the training programs, the evaluation
    rollouts and jax's own caches. Each compiled CPU executable keeps its code in memory maps of
    its own, and a whole study in one process (hundreds of programs) passed the kernel's limit
    of maps per process (vm.max_map_count, 65,530 here: an LLVM "Cannot allocate memory" in the
    demo study's generalisation stage). A program needed again compiles again (or loads from
    the persistent compilation cache)."""
    import jax  # start-up: gtrl --help imports this module

    from eval import protocol  # start-up: gtrl --help imports this module
    from train import loop
    loop.clear_programs()
    protocol.clear_runners()
    jax.clear_caches()
    gc.collect()


def _field_defaults(cls) -> dict:
    """{field: default} of a dataclass's fields that have one."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def run_config(run_dir):
    """The TrainConfig of a run folder (its config.json)."""
    saved = read_json(pathlib.Path(run_dir) / "config.json")
    saved.pop("_preset", None)
    return tc.from_dict(saved)


def export_policies(run_dir) -> dict:
    """Every agent of a finished run's newest checkpoint as RUN/policies/agent_<i>.npz (the
    actor: encoder + head, what the stages after training and a robot need), then
    RUN/policies/manifest.json (written last: its presence means all files are there)."""
    import jax  # start-up: gtrl --help imports this module

    from gtrl_jax.export import export_policy  # start-up: gtrl --help imports this module
    from train.policies import load_agents

    params, cfg, meta = load_agents(run_dir, None)     # one restore for all agents
    folder = pathlib.Path(run_dir) / POLICIES
    folder.mkdir(parents=True, exist_ok=True)
    for a in range(cfg.seeds):
        export_policy(jax.tree_util.tree_map(lambda x, a=a: x[a], params), cfg.model,
                      folder / f"agent_{a}.npz", cfg.env,
                      source=f"{run_dir} (agent {a}, seed {cfg.seed + a}, chunk {meta['chunk']}, "
                             f"{meta['env_steps']} env steps)")
    manifest = {"agents": cfg.seeds, "chunk": meta["chunk"], "env_steps": meta["env_steps"],
                "num_chunks": cfg.num_chunks, "files": [f"agent_{a}.npz" for a in range(cfg.seeds)]}
    write_json(folder / "manifest.json", manifest)
    return manifest


def exported(run_dir, cfg=None) -> bool:
    """Whether a run folder holds the exported policies of its finished training (of `cfg`'s
    length when given)."""
    path = pathlib.Path(run_dir) / POLICIES / "manifest.json"
    if not path.is_file():
        return False
    try:
        manifest = read_json(path)
    except (OSError, ValueError):
        return False
    done = manifest.get("chunk", -1) + 1 >= manifest.get("num_chunks", 1 << 30)
    if cfg is not None:
        done = done and manifest["num_chunks"] == cfg.num_chunks and manifest["agents"] == cfg.seeds
    return done and all((path.parent / f).is_file() for f in manifest.get("files", ()))


def agents(run_dir) -> list[tuple[dict, object]]:
    """[(params, TrainConfig)] of every agent of a run: its exported policies (params =
    {"encoder", "actor"}) when the run finished, else its newest checkpoint's full params."""
    import jax  # start-up: gtrl --help imports this module

    if exported(run_dir):
        from gtrl_jax.networks import make_networks  # start-up: gtrl --help imports this module
        from train.policies import load_pretrained
        cfg = run_config(run_dir)
        template = jax.eval_shape(make_networks(cfg.model, cfg.image_shape).init,
                                  jax.random.PRNGKey(0))
        return [(load_pretrained(pathlib.Path(run_dir) / POLICIES / f"agent_{a}.npz", cfg.model,
                                 cfg.env, template), cfg) for a in range(cfg.seeds)]
    from train.policies import load_agents  # start-up: gtrl --help imports this module
    params, cfg, _ = load_agents(run_dir, None)         # one restore for all agents
    return [(jax.tree_util.tree_map(lambda x, a=a: x[a], params), cfg) for a in range(cfg.seeds)]


def policy_file(run_dir, agent: int = 0) -> pathlib.Path:
    """The exported policy file of one agent of a finished run (exported now if missing)."""
    if not exported(run_dir):
        export_policies(run_dir)
    return pathlib.Path(run_dir) / POLICIES / f"agent_{agent}.npz"


def write_json(path, obj) -> None:
    """Atomic JSON with NaN/inf as null."""
    # start-up: gtrl --help imports this module
    from eval.protocol import write_json as protocol_json
    protocol_json(path, obj)


def read_json(path) -> dict:
    return json.loads(pathlib.Path(path).read_text())
