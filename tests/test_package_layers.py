"""The layers contract of docs/architecture.md: no import cycle, no import that points up, a docstring per module.

Every import counts, at module level or inside a function (and under ``TYPE_CHECKING``), except the
``if __name__ == "__main__":`` block of a script, which runs only as ``python -m`` and is no dependency of the
module. ``from package import name`` depends on ``package.name`` when that is a module, else on ``package``.

The same two counts by an outside tool, grimp (the import graph behind import-linter, the ``test`` extra), which
reads every import statement of a module, a ``__main__`` block's too: 0 cycles and 0 upward imports by both.
"""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"geoprior": ROOT / "geoprior", "geoprior_adapters": ROOT / "adapters"}

#: docs/architecture.md's layers, top to bottom; rooms in one layer must not import each other.
LAYERS: list[tuple[str, ...]] = [
    ("geoprior_adapters",),
    ("geoprior.cli",),
    ("geoprior.train",),
    ("geoprior.eval",),
    ("geoprior.predict",),
    ("geoprior.models", "geoprior.baselines"),
    ("geoprior.decoder",),
    ("geoprior.branches",),
    ("geoprior.layers",),
    ("geoprior.data", "geoprior.shading", "geoprior.surface", "geoprior.render"),
    ("geoprior.checkpoint",),
    ("geoprior.hub",),
    ("geoprior.io",),
    ("geoprior.presets",),
    ("geoprior.config", "geoprior.precision", "geoprior.distributed", "geoprior.depth_normals"),
    ("geoprior.extras",),
    ("geoprior.frames", "geoprior.errors", "geoprior.weights", "geoprior._moved", "geoprior.registry",
     "geoprior.blas", "geoprior.captures"),
]
#: The public face: it re-exports from every layer and nothing imports it from inside the package.
FACE = ("geoprior", "geoprior.__main__")


def _modules() -> dict[str, Path]:
    found = {}
    for package, base in PACKAGES.items():
        for path in sorted(base.rglob("*.py")):
            if any(not (folder / "__init__.py").is_file() for folder in [path.parent, *path.parent.parents]
                   if folder == base or base in folder.parents):
                continue  # a data folder shipped with the package (geoprior/meshroom: Meshroom's node files)
            parts = [package, *path.relative_to(base).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _is_main_block(node: ast.AST) -> bool:
    return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
            and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__")


def _walk(node: ast.AST) -> Iterator[ast.AST]:
    for child in ast.iter_child_nodes(node):
        if _is_main_block(child):
            continue
        yield child
        yield from _walk(child)


def _known(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    targets: set[str] = set()
    for node in _walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            names = [f"{source}.{a.name}" if f"{source}.{a.name}" in MODULES else source for a in node.names]
        else:
            continue
        targets |= {t for t in map(_known, names) if t is not None and t != module}
    return targets


GRAPH = {module: _imports(module) for module in MODULES}


def _layer(module: str) -> tuple[int, str]:
    for index, rooms in enumerate(LAYERS):
        for room in rooms:
            if module == room or module.startswith(room + "."):
                return index, room
    raise AssertionError(f"{module} is in no layer of docs/architecture.md: add it there and to LAYERS")


def test_every_module_has_a_layer_and_says_what_it_owns() -> None:
    missing = []
    for module, path in MODULES.items():
        if module not in FACE:
            _layer(module)
        doc = ast.get_docstring(ast.parse(path.read_text()))
        if not doc or not doc.splitlines()[0].strip():
            missing.append(module)
    assert not missing, f"modules without a first docstring line: {missing}"


def test_no_import_points_up_or_across_a_layer() -> None:
    wrong = []
    for module, targets in GRAPH.items():
        if module in FACE:
            continue
        level, room = _layer(module)
        for target in sorted(targets):
            if target in FACE:
                wrong.append(f"{module} -> {target} (the public face)")
                continue
            target_level, target_room = _layer(target)
            if target_level < level or (target_level == level and target_room != room):
                wrong.append(f"{module} -> {target}")
    assert not wrong, "imports against the layers of docs/architecture.md:\n" + "\n".join(wrong)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative) of ``graph``: module -> imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_import_cycle() -> None:
    assert _cycles(GRAPH) == []


@pytest.mark.parametrize("edges, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ({"a": {"b"}, "b": set()}, []),
])
def test_the_cycle_finder_finds_cycles(edges, expected) -> None:
    """The check above can fail: on a graph with a cycle it reports exactly that cycle."""
    assert _cycles(edges) == expected


def test_the_import_reader_sees_function_level_imports_and_skips_main_blocks(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    source = tmp_path / "probe.py"
    source.write_text('"""Probe."""\ndef f():\n    from geoprior.cli import main\n'
                      'if __name__ == "__main__":\n    import geoprior.train\n')
    monkeypatch.setitem(MODULES, "geoprior.io.probe", source)
    assert _imports("geoprior.io.probe") == {"geoprior.cli"}


# ------------------------------------------------------------------------------- the same counts by an outside tool
def _grimp_graph(*packages: str):
    """grimp's import graph of ``packages``, found on the import path. grimp reads the source (it runs nothing) and
    counts every import statement: at module level, inside functions and classes (lazy imports), under
    ``TYPE_CHECKING`` (kept here) and in an ``if __name__ == "__main__":`` block. No cache is written."""
    import grimp  # the test extra

    return grimp.build_graph(*packages, exclude_type_checking_imports=False, cache_dir=None)


def _grimp_cycles(graph) -> list[tuple[str, str]]:
    """Every import ``a -> b`` on a cycle, by grimp's own chain search (``b`` leads back to ``a``): the edges of
    the strongly connected components of more than one module."""
    return sorted((a, b) for a in graph.modules for b in graph.find_modules_directly_imported_by(a)
                  if a != b and graph.chain_exists(importer=b, imported=a))


def _grimp_upward(graph, layers: list[tuple[str, ...]]) -> list[str]:
    """grimp's import chains against ``layers`` (top to bottom, the rooms of one layer independent)."""
    import grimp

    found = graph.find_illegal_dependencies_for_layers(layers=[grimp.Layer(*rooms, independent=True)
                                                               for rooms in layers])
    return sorted(f"{dependency.importer} -> {dependency.imported}" for dependency in found)


@pytest.fixture(scope="module")
def grimp_graph():
    """grimp's graph of this tree's packages (it finds them by import: the installed ones must be this tree)."""
    for package, base in PACKAGES.items():
        where = [Path(p).resolve() for p in importlib.util.find_spec(package).submodule_search_locations]
        assert where == [base], f"{package} is imported from {where}, not from this tree's {base}"
    return _grimp_graph(*PACKAGES)


def test_grimp_reads_the_modules_and_every_import_counted_here(grimp_graph) -> None:
    """The outside tool sees the modules read here and every import this test counts, those inside functions too;
    what it counts beyond them (a ``__main__`` block's imports) the next two tests hold to the same rules."""
    assert set(grimp_graph.modules) == set(MODULES)
    missed = [f"{module} -> {target}" for module, targets in GRAPH.items() for target in sorted(targets)
              if not grimp_graph.direct_import_exists(importer=module, imported=target)]
    assert not missed, "imports grimp does not see:\n" + "\n".join(missed)


def test_grimp_counts_no_import_cycle(grimp_graph) -> None:
    cycles = _grimp_cycles(grimp_graph)
    assert not cycles, "imports on a cycle, by grimp:\n" + "\n".join(f"{a} -> {b}" for a, b in cycles)


def test_grimp_counts_no_import_against_the_layers(grimp_graph) -> None:
    assert [room for rooms in LAYERS for room in rooms if room not in grimp_graph.modules] == []  # else ignored
    assert _grimp_upward(grimp_graph, LAYERS) == []


def test_grimp_counts_cycles_and_upward_imports_in_functions_and_main_blocks(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The two checks above can fail: a probe package whose cycles and upward import are made only by an import
    inside a function (low -> high) and one in a ``__main__`` block (script -> tool)."""
    probe = tmp_path / "geoprior_cycle_probe"
    probe.mkdir()
    for name, source in {"__init__": "", "high": "from geoprior_cycle_probe import low\n",
                         "low": "def f():\n    from geoprior_cycle_probe import high\n",
                         "tool": "import geoprior_cycle_probe.script\n",
                         "script": 'if __name__ == "__main__":\n    import geoprior_cycle_probe.tool\n'}.items():
        (probe / f"{name}.py").write_text(f'"""Probe."""\n{source}')
    monkeypatch.syspath_prepend(str(tmp_path))
    graph = _grimp_graph("geoprior_cycle_probe")
    high, low, script, tool = (f"geoprior_cycle_probe.{name}" for name in ("high", "low", "script", "tool"))
    assert _grimp_cycles(graph) == [(high, low), (low, high), (script, tool), (tool, script)]
    assert _grimp_upward(graph, [(high,), (low,)]) == [f"{low} -> {high}"]


#: The rooms a test file may be named after (``tests/test_<room>[_<subject>].py``): the package's rooms, the root
#: modules, the adapters, the examples, and ``package`` for checks over the whole package.
TEST_ROOMS = ("adapters", "baselines", "branches", "checkpoint", "cli", "data", "decoder", "eval", "examples",
              "frames", "hub", "io", "layers", "models", "package", "precision", "predict", "render", "shading",
              "surface", "train")


def test_test_files_are_named_after_the_room_they_test() -> None:
    wrong = [path.name for path in sorted((ROOT / "tests").glob("test_*.py"))
             if not any(path.stem == f"test_{room}" or path.stem.startswith(f"test_{room}_") for room in TEST_ROOMS)]
    assert not wrong, f"test files not named test_<room>[_<subject>].py: {wrong}"
