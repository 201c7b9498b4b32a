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


# Library imports inside functions only where an optional dependency or start-up time needs
# them; every other import is at the module's top. Top-level names an import inside a function
# may have anywhere, with the reason:
LAZY_ANYWHERE = {
    "gymnasium": "optional: the gym extra",
    "stable_baselines3": "optional: the sb3 extra",
    "torch": "optional: the sb3 extra",
    "imageio_ffmpeg": "optional: the video extra (MP4 only)",
    "onnxruntime": "optional: the bench extra",
    "ray": "optional: the cluster extra",
    "matplotlib": "start-up: only when a figure is drawn (it picks its backend then)",
    "tensorboardX": "start-up: only with --tensorboard",
}
# Heavy libraries: inside a function only in a module `gtrl --help` imports (START_UP), so that
# the help and the flag errors print without loading them. An own module counts as heavy when
# its import loads one of these that the importing module does not load.
HEAVY = {"jax", "flax", "optax", "orbax", "mujoco", "scipy", "rliable", "arch", "networkx",
         "PIL", "tqdm", "imageio", "pandas"}
# The few other imports inside functions, with their reason.
LAZY_EXCEPTIONS = {
    ("envs.mjx_import", "mujoco"): "runs at import, inside the filter of mjx's probe messages",
    ("gtrl_jax.attention_perturbation", "jax"): "numpy callers (eval/attention.py) need no jax",
}
REASON_TAGS = ("# optional:", "# start-up:", "# robot:", "# cycle:", "# quiet:")
LAZY_PACKAGES = ("envs", "gtrl_jax", "gtrl_common", "train", "eval")


def _start_up_modules() -> set[str]:
    """Our modules that `gtrl --help` (every command's parser) imports."""
    import subprocess
    code = ("import sys, cli.main; cli.main.build_parser(); "
            "print('\\n'.join(sorted(sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split()) & OURS


def _function_imports(tree):
    """The import statements inside function bodies (each once)."""
    seen = {}
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    seen.setdefault(node.lineno, node)
    return [seen[k] for k in sorted(seen)]


def _import_targets(node) -> list[str]:
    """The modules an import loads (`from envs import make_env`: envs' lazy export's module)."""
    import envs
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    out = []
    for a in node.names:
        full = envs._EXPORTS.get(a.name) if node.module == "envs" else f"{node.module}.{a.name}"
        out.append(full if full in OURS else node.module)
    return out


def _loads(module: str, paths: dict, memo: dict) -> set[str]:
    """Top-level names of the third-party packages importing `module` loads (module level)."""
    if module not in memo:
        memo[module] = set()
        parts = module.split(".")
        todo = {".".join(parts[:i]) for i in range(1, len(parts))} & OURS
        if module in paths:
            todo |= _imports(paths[module], OURS, module_level=True)
        out = set()
        for m in todo:
            if m in OURS or m.rsplit(".", 1)[0] in OURS:
                out |= _loads(m if m in OURS else m.rsplit(".", 1)[0], paths, memo)
            elif m.split(".")[0] not in sys.stdlib_module_names:
                out.add(m.split(".")[0])
        memo[module] = out
    return memo[module]


def _reason_comment(lines, node, previous) -> bool:
    """A reason tag on the import, the line above it, on the first of its run of imports, or on
    an import of the same package a few lines above (`import matplotlib; matplotlib.use(...)`)."""
    first = node
    for p in reversed(previous):
        if p.end_lineno + 1 != first.lineno and not (
                p.lineno >= node.lineno - 4 and _import_targets(p)[0].split(".")[0]
                == _import_targets(node)[0].split(".")[0]):
            break
        first = p
    text = lines[first.lineno - 2:node.end_lineno]
    return any(tag in line for line in text for tag in REASON_TAGS)


def test_imports_inside_functions_only_for_optional_or_heavy_libraries():
    start_up = _start_up_modules()
    paths, memo, bad = dict(_modules()), {}, []
    robot = RUNTIME | ENCODER_FILES | {"gtrl_jax.encoders"}
    for module, path in _modules():
        if module.split(".")[0] not in LAZY_PACKAGES:
            continue
        lines = path.read_text().split("\n")
        nodes = _function_imports(ast.parse(lines and "\n".join(lines)))
        for i, node in enumerate(nodes):
            targets = _import_targets(node)
            top = targets[0].split(".")[0]
            where = f"{path.relative_to(ROOT)}:{node.lineno} ({', '.join(targets)})"
            if top in LAZY_ANYWHERE or (module, top) in LAZY_EXCEPTIONS:
                ok = True
            elif module in robot:          # numpy + stdlib at import (the robot runtime)
                ok = top != "numpy" and top not in sys.stdlib_module_names
            elif module in start_up:
                mine = _loads(module, paths, memo)
                ok = top in HEAVY if top not in OURS_TOP else \
                    any((_loads(t, paths, memo) & HEAVY) - mine for t in targets)
            else:
                ok = False
            if not ok:
                bad.append(where + ": move it to the module's top")
            elif not _reason_comment(lines, node, nodes[:i]):
                bad.append(where + f": say why it is here ({', '.join(REASON_TAGS)})")
    assert not bad, "imports inside functions:\n" + "\n".join(bad)


OURS_TOP = set(LAZY_PACKAGES) | {"cli"}
