"""The import graph of `phinav_jax` and `experiments` (scripts/import_graph.py): every import runs
down the layers, inside a split package down its modules' order, and no module or package imports
itself through others (imports inside functions and under `TYPE_CHECKING` count too); the graph
in docs/design.md is the current one.

The layers, bottom first: the package's own top-level modules (serialization, provenance,
optim, ...), scenes, sim, data, then policy / speakers / scoring side by side, evaluation,
training; then experiments.configs, then the experiment scripts and their packages.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
ig = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ig)


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return ig.import_graph()


def test_every_subpackage_has_a_layer():
    pkg = ROOT / "phinav_jax"
    subs = {f"phinav_jax.{p.name}" for p in pkg.iterdir()
            if p.is_dir() and (p / "__init__.py").exists()}
    assert subs <= set(ig.LAYERS), f"give {sorted(subs - set(ig.LAYERS))} a layer in LAYERS"


def test_every_module_of_a_split_package_has_its_place():
    for pkg, order in ig.PACKAGE_ORDER.items():
        folder = ROOT / Path(*pkg.split("."))
        have = {"" if p.stem == "__init__" else p.stem for p in folder.glob("*.py")}
        assert have == set(order), f"{pkg}: PACKAGE_ORDER lists {sorted(order)}, has {sorted(have)}"


def test_no_import_climbs_a_layer(graph):
    assert ig.upward(graph) == set()


def test_no_import_cycle(graph):
    assert ig.cycles(graph) == []


def test_no_cycle_between_packages(graph):
    assert ig.cycles(ig.package_graph(graph)) == []


def test_the_graph_reads_every_kind_of_import(tmp_path):
    files = {
        "phinav_jax/__init__.py": "",
        "phinav_jax/optim.py": "",
        "phinav_jax/sim/__init__.py": "from . import env\n",
        "phinav_jax/sim/env.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                 "    from phinav_jax.data import dataset\n",
        "phinav_jax/data/__init__.py": "",
        "phinav_jax/data/dataset.py": "import phinav_jax.optim\n"
                                      "def f():\n    from ..sim.env import X\n",
        "experiments/__init__.py": "",
        "experiments/train.py": "from phinav_jax.sim import env, X\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    g = ig.import_graph(tmp_path)
    assert g["phinav_jax.sim"] == {"phinav_jax.sim.env"}  # relative, package-level
    assert g["phinav_jax.sim.env"] == {"phinav_jax.data.dataset"}  # under TYPE_CHECKING
    assert g["phinav_jax.data.dataset"] == {"phinav_jax.optim", "phinav_jax.sim.env"}
    assert g["experiments.train"] == {"phinav_jax.sim", "phinav_jax.sim.env"}  # X: a name
    assert ig.upward(g, tmp_path) == {("phinav_jax.sim.env", "phinav_jax.data.dataset")}
    assert ig.cycles(g) == [["phinav_jax.data.dataset", "phinav_jax.sim.env"]]
    assert ig.package_graph(g, tmp_path)["experiments"] == {"phinav_jax.sim"}


def test_the_checks_catch_a_cycle_and_a_climb():
    fake = {"phinav_jax.sim.a": {"phinav_jax.training.b"}, "phinav_jax.training.b":
            {"phinav_jax.sim.a"}}
    assert ig.cycles(fake) == [["phinav_jax.sim.a", "phinav_jax.training.b"]]
    assert ig.upward(fake) == {("phinav_jax.sim.a", "phinav_jax.training.b")}
    assert ig.layer("phinav_jax.optim") == 0 < ig.layer("phinav_jax.training.run")
    assert ig.layer("phinav_jax.training.run") < ig.layer("experiments.configs.common") \
        < ig.layer("experiments.benchmark.runner") == ig.layer("experiments.train")
    assert ig.upward({"phinav_jax.sim.env": {"experiments.train"}}) == {
        ("phinav_jax.sim.env", "experiments.train")}
    # inside a split package: down its order only
    navclip = "phinav_jax.scoring.navclip"
    assert ig.upward({f"{navclip}.model": {f"{navclip}.training"}}) == {
        (f"{navclip}.model", f"{navclip}.training")}
    assert ig.upward({f"{navclip}.training": {f"{navclip}.model"}}) == set()
    assert ig.upward({f"{navclip}.model": {navclip}}) == {(f"{navclip}.model", navclip)}
    assert ig.upward({"experiments.benchmark.tables": {"experiments.benchmark.runner"}})
    with pytest.raises(KeyError, match="PACKAGE_ORDER"):
        ig.upward({"experiments.benchmark.new_stage": {"experiments.benchmark.harness"}})


def test_design_doc_shows_the_current_package_graph(graph):
    text = (ROOT / "docs" / "design.md").read_text()
    assert "## Import graph" in text
    section = text.split("## Import graph", 1)[1].split("\n## ", 1)[0]
    assert ig.render(ig.package_graph(graph)) in section, (
        "docs/design.md's Import graph is stale: paste `python scripts/import_graph.py`'s output "
        "into it")
