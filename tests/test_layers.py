"""The package's layers run one way, and no module imports itself through others.

`systems` <- `safety` <- `envs` / `transforms` <- `modules` <- `algos` <- entry points, with
the maths (`maths`: the DA and the input sets) below `systems` and a few leaf utilities
(`keys`, `errors`, `progress`, `runtime`) usable from anywhere. Every `safe_metarl` import counts,
including those inside functions: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "safe_metarl"

#: layer of each top-level part of the package (a module or a subpackage); lower may not
#: import higher. Equal layers may import each other (no cycles, checked separately).
LAYERS = {
    "keys": 0,
    "errors": 0,
    "progress": 0,
    "runtime": 0,  # the process's threads and allocator (imports torch only)
    "maths": 1,
    "systems": 2,
    "safety": 3,
    "envs": 4,
    "transforms": 4,
    "metrics": 4,
    "modules": 5,
    "algos": 6,
    "validate": 7,
    "evaluation": 7,
    "reporting": 7,
    "api": 8,
    "train": 8,
    "evaluate": 8,
    "report": 8,
    "bench": 8,
    "tune": 8,
    "study": 8,
    "export": 8,
    "__init__": 9,
    "__main__": 9,
    "conf": 8,  # the packaged YAML; importing it registers the schema (algos.settings)
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The package module that an imported name refers to (`a.b.c` -> the longest module)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts = parts[:-1]
    return None


def imports_of(module: str) -> set[str]:
    tree = ast.parse(MODULES[module].read_text())
    is_pkg = MODULES[module].name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(here[: len(here) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            names = [f"{mod}.{a.name}" for a in node.names] + [mod]
        else:
            continue
        for n in names:
            if n.startswith("safe_metarl"):
                r = _resolve(n)
                # a module's own parent packages are initialised before it anyway
                if r is not None and r != module and not module.startswith(r + "."):
                    out.add(r)
    # `from safe_metarl import keys` names the module `safe_metarl.keys`, not the facade
    if any(m.startswith("safe_metarl.") for m in out if m != "safe_metarl"):
        tree_names = {
            f"{node.module}.{a.name}"
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and node.module == "safe_metarl"
            for a in node.names
        }
        if tree_names and all(_resolve(n) != "safe_metarl" for n in tree_names):
            out.discard("safe_metarl")
    return out


def part_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def layer_of(module: str) -> int:
    part = part_of(module)
    if part not in LAYERS:
        raise AssertionError(
            f"{module}: top-level part {part!r} has no layer; add it to tests/test_layers.py LAYERS"
        )
    return LAYERS[part]


GRAPH = {m: imports_of(m) for m in MODULES}


class TestLayers:
    @pytest.mark.parametrize("module", sorted(MODULES))
    def test_no_import_from_a_higher_layer(self, module):
        lo = layer_of(module)
        up = sorted(d for d in GRAPH[module] if layer_of(d) > lo)
        assert not up, f"{module} (layer {lo}) imports higher layers: {up}"

    def test_no_import_cycle(self):
        # Tarjan's strongly connected components over the module graph
        index, low, stack, on, cycles = {}, {}, [], set(), []
        counter = [0]

        def visit(v):
            index[v] = low[v] = counter[0]
            counter[0] += 1
            stack.append(v)
            on.add(v)
            for w in GRAPH[v]:
                if w not in index:
                    visit(w)
                    low[v] = min(low[v], low[w])
                elif w in on:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                # a package importing its own submodules is not a cycle of ideas
                real = [c for c in comp if not any(o.startswith(c + ".") for o in comp)]
                if len(real) > 1:
                    cycles.append(sorted(comp))

        for v in sorted(GRAPH):
            if v not in index:
                visit(v)
        assert not cycles, f"import cycles: {cycles}"

    def test_the_checker_sees_imports(self):
        # the checker itself: known edges of the package are found
        assert "safe_metarl.keys" in GRAPH["safe_metarl.transforms.safety_filter"]
        assert any(d.startswith("safe_metarl.systems") for d in GRAPH["safe_metarl.envs.docking"])

    def test_entry_points_do_not_import_each_other(self):
        """`train` and `evaluate` share the bank evaluation through a library module."""
        entry = {f"safe_metarl.{m}" for m in ("train", "evaluate", "report", "tune", "study")}
        bad = {m: sorted(GRAPH[m] & entry) for m in entry if m in GRAPH and GRAPH[m] & entry}
        assert not bad, f"entry points importing entry points: {bad}"
