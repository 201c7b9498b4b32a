"""The import graph follows the pipeline: nothing imports back up it, and the robot runtime
needs numpy and the standard library only. Every import counts, also those inside functions.

    gtrl_common  <-  envs  <-  train  <-  eval  <-  cli
    gtrl_common  <-  gtrl_jax  <-  train
    gtrl_jax.runtime: numpy and the standard library only, and the encoder files it finds
        through the registry (gtrl_jax/encoders), whose module-level imports are numpy and the
        standard library only (flax inside the functions that build the Flax side); every
        layer may import it (envs does: its frame stacks are the robot's,
        gtrl_jax.runtime.frame_stack)
"""
import ast
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("gtrl_common", "envs", "gtrl_jax", "train", "eval", "cli")
RUNTIME_LAYER = "gtrl_jax.runtime"
# layer -> the layers it may import (besides itself); the runtime's imports of gtrl_jax are
# its encoder files only (test_robot_runtime_is_numpy_and_stdlib_only)
ALLOWED = {
    RUNTIME_LAYER: {"gtrl_jax"},
    "gtrl_common": set(),
    "envs": {"gtrl_common", RUNTIME_LAYER},
    "gtrl_jax": {"gtrl_common", RUNTIME_LAYER},
    "train": {"gtrl_common", "envs", "gtrl_jax", RUNTIME_LAYER},
    "eval": {"gtrl_common", "envs", "gtrl_jax", "train", RUNTIME_LAYER},
    "cli": {"gtrl_common", "envs", "gtrl_jax", "train", "eval", "cli", RUNTIME_LAYER},
}


def _package_modules(*parts) -> set[str]:
    return {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            for p in ROOT.joinpath(*parts).glob("*.py")}


# What a robot copies: the runtime, and the encoder files (all of gtrl_jax/encoders but its
# Flax layers) with numpy + the standard library.
RUNTIME = _package_modules("gtrl_jax", "runtime")
ENCODER_FILES = _package_modules("gtrl_jax", "encoders") - {"gtrl_jax.encoders.flax_layers"}


def _modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            yield name.removesuffix(".__init__"), path


def _module_level(tree):
    """The nodes that run when the module is imported: all but function bodies."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        stack.extend(n for n in ast.iter_child_nodes(node)
                     if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))


def _imports(path, ours=None, module_level: bool = False):
    """Absolute module names imported anywhere in the file (relative imports are not used), or
    at import time only (`module_level`: not inside functions).
    `from pkg import sub` of a module `pkg.sub` in `ours` counts as importing pkg.sub alone
    (the name used is the module's); `from pkg import name` of anything else counts as pkg."""
    out = set()
    tree = ast.parse(path.read_text())
    for node in (_module_level(tree) if module_level else ast.walk(tree)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            named = {f"{node.module}.{a.name}" for a in node.names}
            modules = named & ours if ours is not None else set()
            out |= named
            if ours is None or modules != named:
                out.add(node.module)
    return out


def _layer(module: str) -> str:
    if module == RUNTIME_LAYER or module.startswith(RUNTIME_LAYER + "."):
        return RUNTIME_LAYER
    return module.split(".")[0]


OURS = {name for name, _ in _modules()}
GRAPH = {name: _imports(path, OURS) for name, path in _modules()}


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_imports_follow_the_pipeline(module):
    layer = _layer(module)
    bad = sorted(m for m in GRAPH[module] if m in OURS and _layer(m) != layer
                 and _layer(m) not in ALLOWED[layer])
    assert not bad, f"{module} ({layer}) imports up the pipeline: {bad}"


# numpy, the standard library, and the runtime's and the encoder files' own modules
_ROBOT = set(sys.stdlib_module_names) | {"numpy", "gtrl_jax"} | RUNTIME | ENCODER_FILES


def _foreign(imports) -> list[str]:
    return sorted(m for m in imports               # (`from X import name` lists X.name)
                  if m not in _ROBOT and m.rsplit(".", 1)[0] not in _ROBOT
                  and m.split(".")[0] not in _ROBOT - {"gtrl_jax"})


def test_robot_runtime_is_numpy_and_stdlib_only():
    for module in sorted(RUNTIME & OURS):
        foreign = _foreign(GRAPH[module])
        assert not foreign, f"{module} imports {foreign}: the robot runtime must stay numpy-only"


def test_encoder_files_import_numpy_and_stdlib_only_when_imported():
    """The robot runtime imports them: flax, jax and gtrl_common only inside functions."""
    paths = dict(_modules())
    for module in sorted(ENCODER_FILES):
        foreign = _foreign(_imports(paths[module], OURS, module_level=True))
        assert not foreign, (f"{module} imports {foreign} at module level: the robot runtime "
                             f"imports it, so flax/jax/gtrl_common only inside functions")


def test_robot_runtime_runs_with_jax_flax_and_gtrl_common_absent():
    """The same, run: load the example policy and act, every other package made unimportable."""
    import subprocess
    code = ("import sys\n"
            "for name in ('jax', 'flax', 'optax', 'mujoco', 'gtrl_common'):\n"
            "    sys.modules[name] = None      # `import name` raises ImportError\n"
            "import numpy as np\n"
            "from gtrl_jax.runtime import inference, reference_forward, robot\n"
            "import gtrl_jax.encoders\n"
            "p = inference.load('examples/policies/gtrl_lab_demo.npz')\n"
            "print(p.act(np.zeros((24, 32, 12), np.uint8), np.zeros(2, np.float32)))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr


def test_no_import_cycles_between_modules():
    edges = {m: {i for i in GRAPH[m] if i in OURS and i != m} for m in GRAPH}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_no_command_module_or_private_helper_is_imported_from_outside():
    for path in [*sorted((ROOT / "bench").glob("*.py")), *sorted((ROOT / "tests").glob("*.py")),
                 *(p for _, p in _modules())]:
        source = path.read_text()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module.startswith("cli.commands") and "/cli/" not in str(path):
                    pytest.fail(f"{path.relative_to(ROOT)} imports the command module {node.module}")
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                    and not node.attr.startswith("__") and isinstance(node.value, ast.Name) \
                    and node.value.id in {"loop", "prog", "checkpoint", "inference", "policy_file"}:
                pytest.fail(f"{path.relative_to(ROOT)}: {node.value.id}.{node.attr} is private")


def test_commands_do_not_print_the_mjx_warp_probe(tmp_path):
    """mujoco.mjx prints 'Failed to import warp' (twice) when the optional Warp package is
    absent; envs imports it through envs.mjx_import, which drops exactly those lines."""
    import subprocess
    code = ("import envs.nav_env, eval.throughput; eval.throughput.environment_info(); "
            "print('done')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    assert "Failed to import" not in proc.stdout + proc.stderr
    assert proc.stdout.strip().endswith("done")
