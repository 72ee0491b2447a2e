"""The import graph of `phinav_jax` and `experiments`, read from the source (no module is run).

  python scripts/import_graph.py            # the package-level graph, bottom layer first
  python scripts/import_graph.py --modules  # every module and what it imports

Every `import` counts, inside functions and under `TYPE_CHECKING` too. The layers, bottom first:
the package's own top-level modules (serialization, provenance, optim, ...), scenes, sim, data,
then policy / speakers / scoring side by side, evaluation, training; above them all
`experiments.configs`, then the experiment scripts and their packages. Inside a package named in
`PACKAGE_ORDER` a module imports only the modules listed before it. tests/test_layers.py checks
that no import climbs and that there is no cycle, between modules or between packages.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP = ("phinav_jax", "experiments")
LAYERS = {"phinav_jax": 0, "phinav_jax.scenes": 1, "phinav_jax.sim": 2, "phinav_jax.data": 3,
          "phinav_jax.policy": 4, "phinav_jax.speakers": 4, "phinav_jax.scoring": 4,
          "phinav_jax.evaluation": 5, "phinav_jax.training": 6, "experiments.configs": 7,
          "experiments": 8}
# The modules of a split package, bottom first ("": its __init__, which may name their API).
PACKAGE_ORDER = {
    "phinav_jax.scoring.navclip": ("model", "io", "data", "losses", "training", "metrics", ""),
    "experiments.benchmark": ("", "harness", "output", "tables", "sim_stages", "policy_stages",
                              "phinav_stages", "job", "runner", "__main__"),
    "experiments.reproduce": ("", "suite", "parsers", "findings", "arms", "report", "plan",
                              "fingerprints", "runner", "collect", "cli", "__main__"),
}


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(root: Path = ROOT) -> dict[str, Path]:
    """{dotted name: file} of every module of the packages in TOP."""
    return {module_name(p, root): p for top in TOP for p in sorted((root / top).rglob("*.py"))}


def _imported(node: ast.AST, name: str, is_package: bool) -> list[tuple[str, tuple[str, ...]]]:
    """(module, names imported from it) of an import statement; relative imports resolved."""
    if isinstance(node, ast.Import):
        return [(a.name, ()) for a in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:
        parts = name.split(".")[: len(name.split(".")) - node.level + (1 if is_package else 0)]
        base = ".".join(parts + ([base] if base else []))
    return [(base, tuple(a.name for a in node.names))]


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """{module: the modules of TOP it imports}, a `from package import module` resolved to the
    module."""
    mods = modules(root)
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        out = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            for base, names in _imported(node, name, path.name == "__init__.py"):
                if base.split(".")[0] not in TOP:
                    continue
                subs = [f"{base}.{n}" for n in names if f"{base}.{n}" in mods]
                out |= set(subs) if subs and len(subs) == len(names) else {base, *subs}
        graph[name] = {m for m in out if m in mods and m != name}
    return graph


def package_of(module: str, root: Path = ROOT) -> str:
    """The package whose layer a module has: `phinav_jax.sim` for phinav_jax.sim.env,
    `phinav_jax` for a top-level module of it, `experiments.benchmark` for a module of that
    package, `experiments` for an experiment script."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in PACKAGE_ORDER or cand in LAYERS:
            if (root / Path(*parts[:n])).is_dir():
                return cand
    return parts[0]


def layer(module: str, root: Path = ROOT) -> int:
    """The layer of a module: its own entry of LAYERS, else its closest enclosing one's."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in LAYERS and (n == 1 or (root / Path(*parts[:n])).is_dir()):
            return LAYERS[cand]
    raise KeyError(f"{module}: no layer in LAYERS; give its package one")


def order_in_package(module: str) -> tuple[str, int] | None:
    """(package, rank) of a module of a package in PACKAGE_ORDER, else None."""
    for pkg, order in PACKAGE_ORDER.items():
        if module == pkg:
            return pkg, order.index("")
        if module.startswith(pkg + "."):
            rest = module[len(pkg) + 1:]
            if rest not in order:
                raise KeyError(f"{module}: not in PACKAGE_ORDER[{pkg!r}]; add it in its place")
            return pkg, order.index(rest)
    return None


def upward(graph: dict[str, set[str]], root: Path = ROOT) -> set[tuple[str, str]]:
    """The imports that climb: to a higher layer, or, inside a package of PACKAGE_ORDER, to a
    module listed after the importer."""
    out = set()
    for a, bs in graph.items():
        for b in bs:
            if layer(b, root) > layer(a, root):
                out.add((a, b))
            oa, ob = order_in_package(a), order_in_package(b)
            if oa and ob and oa[0] == ob[0] and ob[1] > oa[1]:
                out.add((a, b))
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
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
                    work.append((w, iter(sorted(graph.get(w, ())))))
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


def package_graph(graph: dict[str, set[str]], root: Path = ROOT) -> dict[str, set[str]]:
    """The module graph collapsed to packages (`package_of`), without self-edges."""
    out: dict[str, set[str]] = {}
    for a, bs in graph.items():
        pa = package_of(a, root)
        out.setdefault(pa, set())
        out[pa] |= {pb for b in bs if (pb := package_of(b, root)) != pa}
    return out


def render(graph: dict[str, set[str]], root: Path = ROOT) -> str:
    """One line per node, bottom layer first: `node (layer L) -> what it imports`."""
    lines = []
    for node in sorted(graph, key=lambda n: (layer(n, root), n)):
        deps = ", ".join(sorted(graph[node], key=lambda n: (layer(n, root), n))) or "-"
        lines.append(f"{node} (layer {layer(node, root)}) -> {deps}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", action="store_true", help="every module, not packages")
    args = parser.parse_args()
    graph = import_graph()
    print(render(graph if args.modules else package_graph(graph)))


if __name__ == "__main__":
    main()
