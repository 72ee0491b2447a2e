"""The notebooks of NOTEBOOKS.md run from top to bottom on the CPU, and NOTEBOOKS.md lists exactly
the notebooks in notebooks/.

Each notebook runs with nbclient in a python3 kernel of this interpreter, with the repository on
its PYTHONPATH, JAX on the CPU and one shared temp dir (`PHINAV_NOTEBOOK_DIR`) for the data and
the runs, so the notebooks share the tiny dataset, as they do when run one after another by hand.
Their compiles go to the suite's persistent compilation cache (`JAX_COMPILATION_CACHE_DIR`, set
in tests/__init__.py), shared with the other tests and kept between runs.

  python -m tests.test_notebooks [NAME.ipynb ...]   # executes them and writes the outputs back
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
CELL_TIMEOUT_S = 900  # a loaded 2-core CPU took 251 s for notebook 3's training cell


def listed_notebooks() -> list[str]:
    """The notebooks NOTEBOOKS.md links to (`[...](notebooks/NAME.ipynb)`), in order."""
    text = (ROOT / "NOTEBOOKS.md").read_text()
    return list(dict.fromkeys(re.findall(r"\]\(notebooks/([\w.-]+\.ipynb)\)", text)))


def kernel_env(work: Path) -> dict[str, str]:
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu", PHINAV_NOTEBOOK_DIR=str(work),
                MPLBACKEND="module://matplotlib_inline.backend_inline")


def execute(name: str, work: Path):
    """Runs notebooks/NAME in a fresh kernel; returns the executed notebook and its seconds.
    A cell error raises nbclient's CellExecutionError, naming the cell and the traceback."""
    import nbclient
    import nbformat

    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    t0 = time.time()
    # "python3" is ipykernel's own spec: jupyter_client starts it with sys.executable.
    client.execute(env=kernel_env(work), cwd=str(NOTEBOOK_DIR))
    return nb, time.time() - t0


def test_notebooks_md_lists_exactly_the_notebooks():
    on_disk = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
    listed = listed_notebooks()
    assert on_disk, "no notebooks in notebooks/"
    assert sorted(listed) == on_disk, f"NOTEBOOKS.md lists {listed}, notebooks/ holds {on_disk}"


def test_each_notebook_starts_with_the_install_cell():
    import nbformat

    for name in listed_notebooks():
        nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
        first_code = next(c for c in nb.cells if c.cell_type == "code")
        assert "import phinav_jax" in first_code.source and "pip" in first_code.source, name


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("notebooks")


@pytest.mark.slow
@pytest.mark.parametrize("name", listed_notebooks())
def test_notebook_runs(name, work):
    nb, _ = execute(name, work)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, errors
    assert any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), name


def main(names: list[str]) -> None:
    """Executes the notebooks (all listed ones by default) and writes their outputs back."""
    import nbformat

    with tempfile.TemporaryDirectory(prefix="phinav_notebooks_") as tmp:
        for name in names or listed_notebooks():
            nb, seconds = execute(name, Path(tmp))
            nbformat.write(nb, NOTEBOOK_DIR / name)
            size = (NOTEBOOK_DIR / name).stat().st_size
            print(f"{name}: {seconds:.1f} s, {size / 1024:.0f} KiB", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
