"""Evaluation during training: the protocol's fixed evaluation set as the callable that
`train.run.train` takes (train/ does not import eval/: the caller hands it in).

    from eval.training_eval import fixed_set_evaluator
    cfg = tc.build(tc.preset("demo"), {"eval_every": 5})
    train(cfg, "runs/x", evaluator=fixed_set_evaluator(cfg))

Each call evaluates every agent with eval/protocol.py on the first cfg.eval_seeds x
cfg.eval_episodes start/goal pairs of the run's world (the same pairs every time, a subset of
`gtrl eval`'s 20 x 50), in the run's own env, with the deterministic policy.
"""
from __future__ import annotations

import jax
import numpy as np

from envs import make_env
from eval import protocol
from gtrl_jax.compile_options import fast_compile_options
from gtrl_jax.networks import make_networks


def fixed_set_evaluator(cfg):
    """params with a leading agent axis -> per agent {"success", "return"} (means over the
    evaluation seeds of cfg.eval_seeds x cfg.eval_episodes episodes)."""
    env = make_env(cfg.world, cfg.env)
    nets = make_networks(cfg.model, cfg.image_shape)
    options = fast_compile_options(cfg.fast_compile)

    def evaluate(params) -> list[dict]:
        out = []
        for agent in range(cfg.seeds):
            one = jax.tree_util.tree_map(lambda x: np.asarray(x)[agent], params)
            res = protocol.evaluate(env, nets, one, cfg.world, cfg.env.max_steps, cfg.env.dt,
                                    cfg.eval_seeds, cfg.eval_episodes, options)
            out.append({"success": res["summary"]["success"]["mean"],
                        "return": res["summary"]["return"]["mean"]})
        return out

    return evaluate
