"""XLA compile options for programs whose compile time matters more than their speed: the
smoke preset's programs and everything that runs once (initialisation).

- `xla_backend_optimization_level` 0: no LLVM optimisation of the generated code.
- `xla_cpu_use_fusion_emitters` false, where this XLA still has the option: the CPU's older
  loop emitters instead of its fusion emitters. A smoke training chunk at level 0 took 16-17 s
  of compile CPU time with the fusion emitters and 7.4-9.4 s without on the 2-core CI CPU
  (jax 0.10.2, three pairs), with the same numbers and ~1.3x slower steps.
An option this jaxlib does not know fails every compile that passes it, so each one is tried
on a one-line program first.
"""
from __future__ import annotations

import functools

import jax
import numpy as np

LEVEL_0 = {"xla_backend_optimization_level": 0}
CPU_QUICK = {"xla_cpu_use_fusion_emitters": False}


@functools.lru_cache(maxsize=None)
def option_known(name: str, value) -> bool:
    """Whether this jaxlib's XLA accepts compile option `name` (options come and go between
    releases)."""
    try:
        jax.jit(lambda x: x + 1).lower(np.float32(0)).compile({name: value})
    except jax.errors.JaxRuntimeError:
        return False
    return True


def quick_compile() -> dict:
    """The `compiler_options` of jax.jit for a program that should compile fast."""
    return {**LEVEL_0, **{k: v for k, v in CPU_QUICK.items() if option_known(k, v)}}


def fast_compile_options(fast: bool) -> dict:
    """jax.jit kwargs for quicker compiles when `fast` (backend optimisation level 0, the CPU's
    loop emitters; slower steps), none otherwise."""
    return {"compiler_options": quick_compile()} if fast else {}
