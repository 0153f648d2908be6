"""The layers are a contract: every import of ``src/ftp1_jax`` (module level and inside functions) runs one way,
``shared`` -> ``embodiment`` -> ``models``/``data`` -> ``training``/``conversion`` -> ``policies``/``tools``/``testing`` ->
``serving`` -> ``sim``; packages of one layer are independent of each other; and no package has an import cycle
among its modules. Imports under ``if TYPE_CHECKING:`` never run and are left out (as import-linter's
``exclude_type_checking_imports``). ``docs/architecture.md`` draws the same map."""

from __future__ import annotations

import ast
import pathlib

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "ftp1_jax"
# shared (file, config and array helpers) sits under embodiment (the sensor registry locates configs/ with it)
LAYERS = (("shared",), ("embodiment",), ("models", "data"), ("training", "conversion"),
          ("policies", "tools", "testing"), ("serving",), ("sim",))  # fmt: skip
LAYER_OF = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def _module_name(path: pathlib.Path) -> tuple[str, bool]:
    parts = ["ftp1_jax", *path.relative_to(SRC).with_suffix("").parts]
    is_pkg = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_pkg else parts), is_pkg


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, module: str, is_pkg: bool) -> list[tuple[int, str]]:
    """(line, imported module or module.name) of every executable import, relative ones resolved."""
    out: list[tuple[int, str]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join([*base, *([node.module] if node.module else [])])
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            out.extend((node.lineno, f"{name}.{a.name}") for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


def _graph() -> dict[str, tuple[pathlib.Path, list[tuple[int, str]]]]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        module, is_pkg = _module_name(path)
        out[module] = (path, _imports(ast.parse(path.read_text(), str(path)), module, is_pkg))
    return out


GRAPH = _graph()


def _package(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "ftp1_jax" else None


def test_every_package_has_a_layer():
    packages = {_package(m) for m in GRAPH} - {None}
    assert packages == set(LAYER_OF), f"packages without a layer: {sorted(packages - set(LAYER_OF))}"


def test_imports_run_down_the_layers():
    bad = []
    for module, (path, imports) in GRAPH.items():
        own = _package(module)
        if own is None:
            continue
        for line, name in imports:
            target = _package(name)
            if target is None or target == own or target not in LAYER_OF:
                continue
            if LAYER_OF[target] >= LAYER_OF[own]:
                kind = "a higher layer" if LAYER_OF[target] > LAYER_OF[own] else "a package of its own layer"
                bad.append(f"{path.relative_to(SRC.parent)}:{line} ({own}) imports {name} ({target}: {kind})")
    assert not bad, "imports against the layer order:\n  " + "\n  ".join(sorted(set(bad)))


def _intra_package_edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for module, (_, imports) in GRAPH.items():
        pkg = _package(module)
        if pkg is None or module == f"ftp1_jax.{pkg}":
            continue  # a package's __init__ re-exports its modules; the modules' own graph is the contract
        edges[module] = {
            n
            for _, n in imports
            if n in GRAPH and n != module and _package(n) == pkg and n != f"ftp1_jax.{pkg}"
        }
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_inside_a_package():
    edges = _intra_package_edges()
    cycles = _cycles(edges)
    described = [" <-> ".join(c) + ": " + "; ".join(f"{a} -> {b}" for a in c for b in sorted(edges[a]) if b in c)
                 for c in cycles]  # fmt: skip
    assert not cycles, "import cycles:\n  " + "\n  ".join(described)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from ftp1_jax.sim import api\n", "ftp1_jax.sim.api"),
        ("def f():\n    from ftp1_jax import sim\n", "ftp1_jax.sim"),
        ("import ftp1_jax.serving.server\n", "ftp1_jax.serving.server"),
        ("from ..sim import api\n", "ftp1_jax.sim.api"),
    ],
)
def test_the_reader_sees_every_kind_of_import(source, expected):
    """The checks can fail: a training module importing a higher layer, in any spelling, is seen."""
    names = [n for _, n in _imports(ast.parse(source), "ftp1_jax.training.train", False)]
    assert expected in names and LAYER_OF[_package(expected)] > LAYER_OF["training"]


def test_the_reader_skips_type_checking_imports_and_finds_cycles():
    source = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ftp1_jax.sim import api\n"
    assert "ftp1_jax.sim.api" not in [n for _, n in _imports(ast.parse(source), "ftp1_jax.training.x", False)]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
