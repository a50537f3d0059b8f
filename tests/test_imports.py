"""The project's import graph, read from the source with ``ast`` (nothing here imports it).

Every ``.py`` file under ``pcal_jax/`` and ``experiments/`` is parsed; each ``import`` —
at module level or inside a function — of a project module is an arrow. ``from pkg import
name`` points at ``pkg.name`` when that is a module, else at ``pkg`` (a package's
``__init__`` is the package); relative imports are resolved. Only the module an import names
is an arrow, not the parent packages Python initialises on the way (else every package whose
``__init__`` re-exports a submodule would be a cycle with it). On that graph:

(a) no import cycle (the failure prints the cycle, each arrow with its file:line);
(b) no arrow from a lower layer of :data:`LAYERS` to a higher one, and none from a package
    past its :data:`CEILINGS`; every project module has a layer ("add it to LAYERS");
(c) every import inside a function body says why on its own line, ``# lazy: <reason>``
    (an optional extra such as torch; XLA/JAX flags that must be set before jax is imported;
    keeping ``--help`` / ``--dry-run`` from importing jax);
(d) ``pcal_jax.losses`` reaches none of :data:`LOSSES_MUST_NOT_REACH`, directly or not.

The last tests run the same checks on small synthetic trees, so that the checker cannot pass
by finding nothing.
"""

from __future__ import annotations

import ast
import collections
import dataclasses
import io
import re
import tokenize
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pcal_jax", "experiments")

# Module prefix -> layer. A prefix covers the module of that name and everything under it (a
# package's submodules); the longest matching prefix wins. A module may import its own layer
# and lower ones, never a higher one; imports within a layer are allowed while they make no
# cycle (test (a)). A project module that no entry covers fails the test: place new files here
# on purpose. Entries for modules that do not exist (yet) are fine.
LAYERS: Dict[str, int] = {
    # 0: foundations, no project imports beyond this layer.
    "pcal_jax": 0,  # the package's own __init__ only (see EXACT)
    "pcal_jax.sphere": 0,
    "pcal_jax.io": 0,
    "pcal_jax.validate": 0,  # scalar checks of config fields and arguments
    "pcal_jax.native": 0,
    # 1: geometry and array tools on top of sphere.
    "pcal_jax.stretch": 1,
    "pcal_jax.warp": 1,
    "pcal_jax.knn": 1,
    "pcal_jax.pointcloud": 1,
    "pcal_jax.style": 1,
    "pcal_jax.metrics": 1,
    "pcal_jax.shifts": 1,
    # 2
    "pcal_jax.views": 2,
    # 3: the loss terms (a module or a package).
    "pcal_jax.losses": 3,
    # 4: the network, its files, configuration.
    "pcal_jax.model": 4,
    "pcal_jax.checkpoint": 4,
    "pcal_jax.convert": 4,
    "pcal_jax.config": 4,
    # 5
    "pcal_jax.methods": 5,
    # 6
    "pcal_jax.adapt": 6,
    "pcal_jax.protocols": 6,
    # 7: data sets. Placed above the core so that nothing in layers 0-6 loads data; what data
    # itself may import is capped by CEILINGS (today it imports only io and sphere).
    "pcal_jax.data": 7,
    # 8
    "pcal_jax.tasks": 8,
    # 9: scripts.
    "experiments": 9,
}
# Entries of LAYERS that cover only the module of that very name, not the ones below it (else
# "pcal_jax" would place every new pcal_jax module silently).
EXACT = frozenset({"pcal_jax"})
# Prefix -> the highest layer its modules may import outside the prefix itself.
CEILINGS: Dict[str, int] = {"pcal_jax.data": 1}

LOSSES = "pcal_jax.losses"
LOSSES_MUST_NOT_REACH = ("pcal_jax.model", "pcal_jax.data", "pcal_jax.methods", "pcal_jax.adapt",
                         "pcal_jax.protocols", "experiments")

_LAZY_COMMENT = re.compile(r"#\s*lazy:\s*\S")


# --------------------------------------------------------------------------- the graph


@dataclasses.dataclass(frozen=True)
class Import:
    """One import statement's arrow (``target`` None for an import of a non-project module)."""

    source: str
    target: Optional[str]
    file: str  # relative to the scanned root
    line: int
    in_function: bool
    has_reason: bool

    @property
    def where(self) -> str:
        return f"{self.file}:{self.line}"


@dataclasses.dataclass
class Graph:
    modules: Dict[str, str]  # module name -> file (relative)
    imports: List[Import]

    def arrows(self) -> List[Import]:
        """Imports of project modules other than the importer itself."""
        return [i for i in self.imports if i.target is not None and i.target != i.source]

    def adjacency(self) -> Dict[str, Dict[str, Import]]:
        """source -> target -> its first import (lowest line) of that target."""
        out: Dict[str, Dict[str, Import]] = collections.defaultdict(dict)
        for arrow in sorted(self.arrows(), key=lambda i: (i.file, i.line)):
            out[arrow.source].setdefault(arrow.target, arrow)
        return out


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _comment_lines(source: str) -> Dict[int, str]:
    comments: Dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string
    return comments


class _Visitor(ast.NodeVisitor):
    def __init__(self):
        self.found: List[Tuple[ast.stmt, bool]] = []  # (import node, inside a function)
        self._depth = 0

    def _function(self, node):
        self._depth += 1
        self.generic_visit(node)
        self._depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node):
        self.found.append((node, self._depth > 0))

    visit_ImportFrom = visit_Import


def _targets(node: ast.stmt, module: str, is_package: bool, modules: Mapping[str, str],
             packages: Sequence[str]) -> List[Optional[str]]:
    """The project modules one import statement names (None for each non-project name)."""
    if isinstance(node, ast.Import):
        return [alias.name if alias.name.split(".")[0] in packages else None for alias in node.names]
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        if node.level > 1:
            base = base[: len(base) - (node.level - 1)]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    if name.split(".")[0] not in packages:
        return [None]
    return [f"{name}.{alias.name}" if f"{name}.{alias.name}" in modules else name for alias in node.names]


def scan(root: Path, packages: Sequence[str] = PACKAGES) -> Graph:
    """Parse every ``.py`` file of ``packages`` under ``root`` into a :class:`Graph`."""
    files = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            if "__pycache__" not in path.parts:
                files[module_name(root, path)] = path
    modules = {name: path.relative_to(root).as_posix() for name, path in files.items()}
    imports = []
    for name, path in files.items():
        source = path.read_text()
        comments = _comment_lines(source)
        visitor = _Visitor()
        visitor.visit(ast.parse(source, filename=str(path)))
        for node, in_function in visitor.found:
            has_reason = any(_LAZY_COMMENT.search(comments.get(line, ""))
                             for line in range(node.lineno, (node.end_lineno or node.lineno) + 1))
            for target in _targets(node, name, path.name == "__init__.py", modules, packages):
                imports.append(Import(name, target, modules[name], node.lineno, in_function, has_reason))
    return Graph(modules, imports)


# --------------------------------------------------------------------------- the checks


def covers(prefix: str, name: str, exact: Iterable[str] = EXACT) -> bool:
    return name == prefix or (prefix not in exact and name.startswith(prefix + "."))


def layer_of(name: str, layers: Mapping[str, int] = LAYERS, exact: Iterable[str] = EXACT) -> Optional[int]:
    matches = [p for p in layers if covers(p, name, exact)]
    return layers[max(matches, key=len)] if matches else None


def _path_text(path: Sequence[Import]) -> str:
    return path[0].source + "".join(f"\n    -> {i.target}  ({i.where})" for i in path)


def cycle_problems(graph: Graph) -> List[str]:
    """One message per strongly connected set of modules: its members and one shortest cycle."""
    adjacency = graph.adjacency()
    nodes = sorted(set(adjacency) | {t for targets in adjacency.values() for t in targets})
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack = set()
    components: List[List[str]] = []

    def connect(v: str) -> None:  # Tarjan; the graph is a few dozen modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in adjacency.get(v, {}):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in nodes:
        if v not in index:
            connect(v)
    problems = []
    for component in sorted(components):
        members, start = set(component), component[0]
        previous: Dict[str, Import] = {}
        queue = collections.deque([start])
        while queue:  # breadth first, inside the component, back to start
            v = queue.popleft()
            for w, arrow in adjacency[v].items():
                if w in members and w not in previous:
                    previous[w] = arrow
                    queue.append(w)
            if start in previous:
                break
        path, node = [], start
        while True:
            path.append(previous[node])
            node = previous[node].source
            if node == start:
                break
        problems.append(f"import cycle among {component}:\n  " + _path_text(path[::-1]))
    return problems


def unknown_problems(graph: Graph, layers: Mapping[str, int] = LAYERS, exact: Iterable[str] = EXACT) -> List[str]:
    problems = [f"{name} ({file}) has no layer: add it to LAYERS in tests/test_imports.py"
                for name, file in sorted(graph.modules.items()) if layer_of(name, layers, exact) is None]
    for arrow in graph.arrows():
        if arrow.target not in graph.modules and layer_of(arrow.target, layers, exact) is None:
            problems.append(f"{arrow.where}: {arrow.source} imports {arrow.target}, which has no layer: "
                            "add it to LAYERS in tests/test_imports.py")
    return problems


def layer_problems(graph: Graph, layers: Mapping[str, int] = LAYERS, exact: Iterable[str] = EXACT,
                   ceilings: Mapping[str, int] = CEILINGS) -> List[str]:
    """Arrows from a lower layer to a higher one, and past a package's ceiling."""
    problems = []
    for arrow in graph.arrows():
        source, target = layer_of(arrow.source, layers, exact), layer_of(arrow.target, layers, exact)
        if source is None or target is None:
            continue  # unknown_problems names them
        if target > source:
            problems.append(f"{arrow.where}: {arrow.source} (layer {source}) imports {arrow.target} "
                            f"(layer {target}), a higher layer")
        for prefix, ceiling in ceilings.items():
            if covers(prefix, arrow.source, exact) and not covers(prefix, arrow.target, exact) and target > ceiling:
                problems.append(f"{arrow.where}: {arrow.source} imports {arrow.target} (layer {target}); "
                                f"{prefix} may import only layers 0-{ceiling} and itself")
    return sorted(set(problems))


def lazy_problems(graph: Graph) -> List[str]:
    """Imports inside a function body without a ``# lazy: <reason>`` comment on their lines."""
    seen = sorted({(i.file, i.line) for i in graph.imports if i.in_function and not i.has_reason})
    return [f"{file}:{line}: import inside a function without a '# lazy: <reason>' comment "
            "(move it to the module's top, or say why it must wait)" for file, line in seen]


def reach_problems(graph: Graph, source_prefix: str, forbidden: Sequence[str],
                   exact: Iterable[str] = EXACT) -> List[str]:
    """Modules of ``forbidden`` that modules under ``source_prefix`` reach, with the path to each."""
    adjacency = graph.adjacency()
    starts = sorted(m for m in graph.modules if covers(source_prefix, m, exact))
    previous: Dict[str, Optional[Import]] = {m: None for m in starts}
    queue = collections.deque(starts)
    problems = []
    while queue:
        v = queue.popleft()
        for w, arrow in adjacency.get(v, {}).items():
            if w in previous:
                continue
            previous[w] = arrow
            queue.append(w)
            if any(covers(f, w, exact) for f in forbidden):
                path, node = [], w
                while previous[node] is not None:
                    path.append(previous[node])
                    node = previous[node].source
                problems.append(f"{source_prefix} reaches {w}:\n  " + _path_text(path[::-1]))
    return problems


# --------------------------------------------------------------------------- the project


def assert_none(problems: List[str]) -> None:
    assert not problems, f"{len(problems)} problem(s):\n" + "\n".join(problems)


PROJECT = scan(REPO)


def test_the_scan_sees_the_project():
    assert {"pcal_jax.sphere", "pcal_jax.data", "experiments"} <= set(PROJECT.modules)
    assert any(i.source == "pcal_jax.data.splits" and i.target == "pcal_jax.io" for i in PROJECT.imports)


def test_no_import_cycles():
    assert_none(cycle_problems(PROJECT))


def test_every_project_module_has_a_layer():
    assert_none(unknown_problems(PROJECT))


def test_no_import_against_the_layers():
    assert_none(layer_problems(PROJECT))


def test_function_level_imports_say_why():
    assert_none(lazy_problems(PROJECT))


def test_losses_reach_no_model_data_method_or_script():
    assert_none(reach_problems(PROJECT, LOSSES, LOSSES_MUST_NOT_REACH))


# --------------------------------------------------------------------------- the checker itself


def _tree(root: Path, files: Mapping[str, str]) -> Graph:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return scan(root, ("pkg",))


TOY_LAYERS = {"pkg": 0, "pkg.a": 0, "pkg.b": 0, "pkg.low": 0, "pkg.high": 1, "pkg.sub": 1}
TOY_EXACT = frozenset({"pkg"})


def test_checker_finds_a_cycle_through_a_function_level_import(tmp_path):
    graph = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg import b\n",
        "pkg/b.py": "def f():\n    from . import a  # lazy: test\n",
    })
    problems = cycle_problems(graph)
    assert len(problems) == 1
    assert "['pkg.a', 'pkg.b']" in problems[0]
    assert "-> pkg.b  (pkg/a.py:1)" in problems[0] and "-> pkg.a  (pkg/b.py:2)" in problems[0]
    assert not lazy_problems(graph)


def test_checker_finds_an_upward_arrow_and_an_unplaced_module(tmp_path):
    graph = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low.py": "import os\n\nimport pkg.high\n",
        "pkg/high.py": "x = 1\n",
        "pkg/stray.py": "",
    })
    assert not cycle_problems(graph)
    assert layer_problems(graph, TOY_LAYERS, TOY_EXACT, {}) == [
        "pkg/low.py:3: pkg.low (layer 0) imports pkg.high (layer 1), a higher layer"]
    assert unknown_problems(graph, TOY_LAYERS, TOY_EXACT) == [
        "pkg.stray (pkg/stray.py) has no layer: add it to LAYERS in tests/test_imports.py"]


def test_checker_finds_a_lazy_import_without_a_reason(tmp_path):
    graph = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": ("import json  # lazy: not needed at module level\n\n"
                     "def f():\n    import os\n    from pkg import b  # lazy: optional extra\n"
                     "    from pkg import (\n        b,\n    )  # lazy: the comment may close the statement\n"
                     "    import re  # a comment without the reason\n"),
        "pkg/b.py": "",
    })
    assert lazy_problems(graph) == [
        "pkg/a.py:4: import inside a function without a '# lazy: <reason>' comment "
        "(move it to the module's top, or say why it must wait)",
        "pkg/a.py:9: import inside a function without a '# lazy: <reason>' comment "
        "(move it to the module's top, or say why it must wait)",
    ]


def test_checker_resolves_packages_relative_imports_and_ceilings(tmp_path):
    graph = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/sub/__init__.py": "from .inner import thing\nfrom .. import low\n",
        "pkg/sub/inner.py": "from pkg.sub import helper\nfrom ..high import y\nfrom pkg import a, sub\n",
        "pkg/sub/helper.py": "",
        "pkg/low.py": "",
        "pkg/high.py": "",
        "pkg/a.py": "",
    })
    arrows = {(i.source, i.target) for i in graph.arrows()}
    assert arrows == {("pkg.sub", "pkg.sub.inner"), ("pkg.sub", "pkg.low"), ("pkg.sub.inner", "pkg.sub.helper"),
                      ("pkg.sub.inner", "pkg.high"), ("pkg.sub.inner", "pkg.a"), ("pkg.sub.inner", "pkg.sub")}
    assert len(cycle_problems(graph)) == 1  # pkg.sub <-> pkg.sub.inner
    assert layer_problems(graph, TOY_LAYERS, TOY_EXACT, {"pkg.sub": 0}) == [
        "pkg/sub/inner.py:2: pkg.sub.inner imports pkg.high (layer 1); pkg.sub may import only layers 0-0 and itself"]
    assert layer_of("pkg.new", TOY_LAYERS, TOY_EXACT) is None and layer_of("pkg.sub.x", TOY_LAYERS, TOY_EXACT) == 1


def test_checker_follows_indirect_reach(tmp_path):
    graph = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "import pkg.b\n",
        "pkg/b.py": "def f():\n    import pkg.high  # lazy: test\n",
        "pkg/high.py": "",
    })
    (problem,) = reach_problems(graph, "pkg.a", ["pkg.high"], TOY_EXACT)
    assert problem == "pkg.a reaches pkg.high:\n  pkg.a\n    -> pkg.b  (pkg/a.py:1)\n    -> pkg.high  (pkg/b.py:2)"
    assert not reach_problems(graph, "pkg.high", ["pkg.a"], TOY_EXACT)
