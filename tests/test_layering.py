"""The import graph follows the pipeline: nothing imports back up it, and the robot runtime
needs numpy and the standard library only. Every import counts, also those inside functions.

    gtrl_common  <-  envs  <-  train  <-  eval  <-  cli
    gtrl_common  <-  gtrl_jax  <-  train
    gtrl_jax.runtime: numpy and the standard library only, so every layer may import it
    (envs does: its frame stacks are the robot's, gtrl_jax.runtime.frame_stack)
"""
import ast
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("gtrl_common", "envs", "gtrl_jax", "train", "eval", "cli")
RUNTIME_LAYER = "gtrl_jax.runtime"
# layer -> the layers it may import (besides itself)
ALLOWED = {
    RUNTIME_LAYER: set(),
    "gtrl_common": set(),
    "envs": {"gtrl_common", RUNTIME_LAYER},
    "gtrl_jax": {"gtrl_common", RUNTIME_LAYER},
    "train": {"gtrl_common", "envs", "gtrl_jax", RUNTIME_LAYER},
    "eval": {"gtrl_common", "envs", "gtrl_jax", "train", RUNTIME_LAYER},
    "cli": {"gtrl_common", "envs", "gtrl_jax", "train", "eval", "cli", RUNTIME_LAYER},
}
# What a robot copies: numpy + the standard library, and each other.
RUNTIME = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
           for p in (ROOT / "gtrl_jax" / "runtime").glob("*.py")}


def _modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            yield name.removesuffix(".__init__"), path


def _imports(path, ours=None):
    """Absolute module names imported anywhere in the file (relative imports are not used).
    `from pkg import sub` of a module `pkg.sub` in `ours` counts as importing pkg.sub alone
    (the name used is the module's); `from pkg import name` of anything else counts as pkg."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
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


def test_robot_runtime_is_numpy_and_stdlib_only():
    # numpy, the standard library, and the runtime's own files (as `gtrl_jax.X` in the package,
    # as `X` when a robot copies the files side by side)
    allowed = set(sys.stdlib_module_names) | {"numpy", "gtrl_jax", "gtrl_jax.runtime"} | RUNTIME \
        | {m.rsplit(".", 1)[1] for m in RUNTIME}
    for module in sorted(RUNTIME & OURS):
        foreign = sorted(m for m in GRAPH[module]       # (`from X import name` lists X.name)
                         if m not in allowed and m.rsplit(".", 1)[0] not in allowed
                         and m.split(".")[0] not in allowed - {"gtrl_jax"})
        assert not foreign, f"{module} imports {foreign}: the robot runtime must stay numpy-only"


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
