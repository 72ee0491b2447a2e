"""The import graph of `phinav_jax`: every import runs down the layers, and no module imports
itself through others (imports inside functions and under `TYPE_CHECKING` count too).

The layers, bottom first: the package's own top-level modules (serialization, provenance,
optim, ...), scenes, sim, data, then policy / speakers / scoring side by side, evaluation,
training. `experiments/` sits above them all and is not checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "phinav_jax"
LAYERS = {"": 0, "scenes": 1, "sim": 2, "data": 3, "policy": 4, "speakers": 4, "scoring": 4,
          "evaluation": 5, "training": 6}
KNOWN_UPWARD: set[tuple[str, str]] = set()  # none left; an entry here must name its reason


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """{module: the phinav_jax modules it imports}, a `from package import module` resolved to
    the module."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names if a.name.startswith("phinav_jax")}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                    node.module.startswith("phinav_jax"):
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    out.add(sub if sub in modules else node.module)
        graph[name] = {m for m in out if m in modules and m != name}
    return graph


def _layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1 or (len(parts) == 2 and not (PACKAGE / parts[1]).is_dir()):
        return LAYERS[""]  # the package itself, or a top-level module of it
    return LAYERS[parts[1]]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_every_subpackage_has_a_layer():
    subs = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert subs <= set(LAYERS), f"give {sorted(subs - set(LAYERS))} a layer in LAYERS"


def test_no_import_climbs_a_layer():
    graph = import_graph()
    upward = {(a, b) for a, bs in graph.items() for b in bs if _layer(b) > _layer(a)}
    assert upward - KNOWN_UPWARD == set(), sorted(upward - KNOWN_UPWARD)
    assert KNOWN_UPWARD <= upward, f"fixed, remove from KNOWN_UPWARD: {KNOWN_UPWARD - upward}"


def test_no_import_cycle():
    assert _cycles(import_graph()) == []


def test_the_checks_catch_a_cycle_and_a_climb():
    fake = {"phinav_jax.sim.a": {"phinav_jax.training.b"}, "phinav_jax.training.b":
            {"phinav_jax.sim.a"}}
    assert _cycles(fake) == [["phinav_jax.sim.a", "phinav_jax.training.b"]]
    assert _layer("phinav_jax.training.b") > _layer("phinav_jax.sim.a")
    assert _layer("phinav_jax.optim") == 0
