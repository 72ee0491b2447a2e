"""The fast tier (`make test-fast`, the `fast` mark of tests/conftest.py) tests every module of
phinav_jax: each module is imported by a test file that has at least one test in the tier."""

from __future__ import annotations

import ast
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import phinav_jax

ROOT = Path(__file__).resolve().parents[1]


def package_modules() -> set[str]:
    """Every module of phinav_jax that is not a package's __init__."""
    return {m.name for m in pkgutil.walk_packages(phinav_jax.__path__, "phinav_jax.")
            if not m.ispkg}


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The phinav_jax modules that the file at `path` imports (`from a.b import c` counts a.b.c
    where that is a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    # A package imported whole (`from phinav_jax.scoring import navclip`) counts for the modules
    # its __init__ imports: the test reaches them through its names.
    for name in list(found):
        init = Path(phinav_jax.__path__[0]).parent / name.replace(".", "/") / "__init__.py"
        if init.exists() and name != "phinav_jax":
            found |= {m for m in _init_imports(init) if m.startswith(name + ".")}
    return found & known


def _init_imports(init: Path) -> set[str]:
    pkg = ".".join(init.relative_to(Path(phinav_jax.__path__[0]).parent).parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(init.read_text(), str(init))):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            base = (pkg if node.level == 1 else mod) if node.level <= 1 else None
            if base is None:
                continue
            full = f"{pkg}.{mod}" if node.level == 1 and mod else base
            out.add(full)
            out.update(f"{full}.{a.name}" for a in node.names)
    return out


def fast_test_files() -> set[Path]:
    """The files of the tests that `pytest -m fast` selects, from a collection in a subprocess."""
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "fast", "-p",
         "no:cacheprovider", "tests"], cwd=ROOT, capture_output=True, text=True, timeout=600,
        env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return {ROOT / line.split("::")[0] for line in proc.stdout.splitlines() if "::" in line}


def test_imported_modules_reads_both_import_forms(tmp_path):
    f = tmp_path / "t.py"
    f.write_text("import phinav_jax.files\nfrom phinav_jax.sim import env, NavEnv\n"
                 "from phinav_jax.policy.cma import init\nimport numpy\n")
    known = {"phinav_jax.files", "phinav_jax.sim.env", "phinav_jax.policy.cma",
             "phinav_jax.optim"}
    assert imported_modules(f, known) == known - {"phinav_jax.optim"}


def test_every_module_has_a_test_in_the_fast_tier():
    modules = package_modules()
    assert "phinav_jax.training.trainer" in modules and "phinav_jax.files" in modules
    files = fast_test_files()
    assert ROOT / "tests" / "test_loops_fast.py" in files
    covered = set().union(*(imported_modules(f, modules) for f in files))
    missing = sorted(modules - covered)
    assert not missing, (
        f"no test file with a test in the fast tier imports {', '.join(missing)}: add a unit test "
        "that needs none of tests/conftest.py's HEAVY_FIXTURES (or mark one fast)")
