"""The layering of pyproject.toml's import-linter contracts holds, and breaking it fails the suite.

The contracts are the architecture: the command line on top wires the parts,
and the daemon's path (runtime, depth) never imports calibration, the optical
model, the simulator or the baselines -- the model-free claim, in code.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _lint_imports(package_parent: Path) -> subprocess.CompletedProcess:
    """lint-imports with pyproject.toml's contracts, on the prismdepth package found in ``package_parent``."""
    exe = shutil.which("lint-imports", path=os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    if exe is None:
        pytest.fail("lint-imports (PyPI import-linter) is not installed; it is in the dev extra: "
                    "pip install -e '.[dev]' (./scripts/test does)")
    env = {**os.environ, "PYTHONPATH": str(package_parent)}
    # --no-cache: a copied package must not be judged by the checkout's cached graph.
    return subprocess.run([exe, "--no-cache", str(REPO / "pyproject.toml")], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_import_contracts_hold():
    run = _lint_imports(REPO / "daemon")
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "kept, 0 broken" in run.stdout, run.stdout[-2000:]


@pytest.mark.parametrize("module, forbidden", [
    ("runtime/pipeline.py", "from ..calib.build import build_band_tables"),
    ("depth/band.py", "from ..optics.prism import Prism"),
    ("runtime/daemon.py", "from ..sim.scene import load_scene"),
    ("formats/tables.py", "from ..depth.params import DepthParams"),
    ("depth/fuse.py", "import scipy.spatial"),
])
def test_a_forbidden_import_breaks_a_contract(tmp_path, module, forbidden):
    # A copy of the package with one import the architecture forbids: lint-imports must refuse it and name it.
    shutil.copytree(REPO / "daemon" / "prismdepth", tmp_path / "prismdepth",
                    ignore=shutil.ignore_patterns("__pycache__"))
    path = tmp_path / "prismdepth" / module
    text = path.read_text()
    anchor = "from __future__ import annotations\n"
    assert anchor in text
    path.write_text(text.replace(anchor, anchor + "\n" + forbidden + "  # noqa: F401\n", 1))
    run = _lint_imports(tmp_path)
    assert run.returncode != 0, run.stdout[-3000:]
    assert "BROKEN" in run.stdout
    importer = "prismdepth." + module.removesuffix(".py").replace("/", ".")
    assert importer in run.stdout, run.stdout[-3000:]
