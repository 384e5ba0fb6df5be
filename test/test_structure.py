"""The package's module structure: no import circles (TYPE_CHECKING imports aside)."""

import ast
from pathlib import Path
from typing import Dict, List, Set

PACKAGE = Path(__file__).resolve().parents[1] / 'cvdsfm_ros'


def _modules() -> Dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob('*.py'):
        parts = p.relative_to(PACKAGE.parent).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = p
    return out


def _imports(path: Path, name: str, known: Set[str]) -> Set[str]:
    """Modules of the package that ``path`` imports anywhere (function bodies included)."""
    out: Set[str] = set()
    package = name if path.name == '__init__.py' else name.rsplit('.', 1)[0]

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:  # noqa: N802
            t = node.test
            if getattr(t, 'id', None) == 'TYPE_CHECKING' or \
                    getattr(t, 'attr', None) == 'TYPE_CHECKING':
                for n in node.orelse:
                    self.visit(n)
                return
            self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:  # noqa: N802
            out.update(a.name for a in node.names)

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:  # noqa: N802
            if node.level:
                base = package.split('.')[:len(package.split('.')) - node.level + 1]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ''
            subs = [f'{mod}.{a.name}' for a in node.names if f'{mod}.{a.name}' in known]
            out.update(subs)  # `from pkg import module` needs the module, not all of pkg
            if len(subs) < len(node.names):
                out.add(mod)

    Visitor().visit(ast.parse(path.read_text()))
    return {m for m in out if m in known and m != name}


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on: Set[str] = set()
    out: List[List[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_circle():
    """The check itself: a two-module circle and a longer one are found, a chain is not."""
    graph = {'a': {'b'}, 'b': {'a'}, 'c': {'d'}, 'd': {'e'}, 'e': {'c'}, 'f': {'a'}}
    assert sorted(_cycles(graph)) == [['a', 'b'], ['c', 'd', 'e']]
    assert _cycles({'a': {'b'}, 'b': set()}) == []


def test_no_import_circles_in_the_package():
    """No module imports one that (directly or not) imports it back."""
    mods = _modules()
    graph = {m: _imports(p, m, set(mods)) for m, p in mods.items()}
    assert 'cvdsfm_ros.core.mapping.state' in graph['cvdsfm_ros.core.mapping.mapper']
    assert _cycles(graph) == []
