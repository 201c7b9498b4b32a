"""The docs run as written: every ```python block of README.md and docs/*.md runs in a fresh
interpreter, in an empty folder holding a policy.npz exported from the tests' shared smoke run
(tests/conftest.py), as `gtrl export` writes it. A block that cannot run there (it needs a robot,
a GPU or a long training run) is fenced ```python no-run instead and is not run. The README stays
within 200 lines, and every relative link of these pages points at a file that exists."""
import os
import pathlib
import re
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python([^\n]*)\n(.*?)^```[ \t]*$", re.S | re.M)
NO_RUN = "no-run"


def _blocks():
    """(page:index, info string, code) of every ```python block."""
    out = []
    for page in PAGES:
        for i, m in enumerate(FENCE.finditer(page.read_text())):
            out.append((f"{page.relative_to(ROOT)}:{i}", m.group(1).strip(), m.group(2)))
    return out


BLOCKS = _blocks()
RUN = [(name, code) for name, info, code in BLOCKS if info != NO_RUN]


def test_every_python_block_is_run_or_marked():
    """A fence's info string is empty or `no-run`: a typo must not silently skip a block."""
    assert len(RUN) >= 5
    assert {info for _, info, _ in BLOCKS} <= {"", NO_RUN}


def test_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)   # not inside code
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#")[0]).resolve()
        assert path.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"


@pytest.fixture(scope="module")
def exported_policy(smoke_run_dir, tmp_path_factory):
    from train.policies import export_agent
    out = tmp_path_factory.mktemp("readme") / "policy.npz"
    export_agent(smoke_run_dir["dir"], None, 0, out)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name,code", RUN, ids=[name for name, _ in RUN])
def test_doc_block_runs(name, code, exported_policy, tmp_path):
    shutil.copy(exported_policy, tmp_path / "policy.npz")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{name} failed:\n{code}\n{proc.stderr[-2000:]}"
