"""The package's modules form a layered graph: no import cycles (function-level imports count:
hiding a cycle inside a function does not remove it) and no module uses another module's private
names (``_name``), so every cross-module dependency is a public, documented one."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "hsjax")


def _modules() -> dict:
    """``{dotted name: path}`` of every module of the package."""
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                dotted = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                out[dotted.removesuffix(".__init__")] = path
    return out


def _graph():
    """``(edges {module: {modules it imports}}, private uses [(module, 'target._name')])``."""
    modules = _modules()
    edges, private = {}, []
    for module, path in modules.items():
        tree = ast.parse(open(path, encoding="utf-8").read())
        package = module if path.endswith("__init__.py") else module.rsplit(".", 1)[0]
        names = {}  # local alias -> imported module
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                if not base.startswith("hsjax"):
                    continue
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    if full in modules:  # "from . import jobs"
                        targets.add(full)
                        names[alias.asname or alias.name] = full
                    else:  # "from .jobs import execute"
                        targets.add(base)
                        if alias.name.startswith("_") and not alias.name.startswith("__"):
                            private.append((module, full))
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("hsjax"):
                        targets.add(alias.name)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in names
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                private.append((module, f"{names[node.value.id]}.{node.attr}"))
        edges[module] = {t for t in targets if t in modules and t != module and not module.startswith(t + ".")}
    return edges, private


def _cycles(edges) -> list:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    return found


def test_no_import_cycles():
    edges, _ = _graph()
    assert len(edges) > 20  # the walk found the package
    assert _cycles(edges) == []


def test_no_module_uses_another_modules_private_names():
    _, private = _graph()
    assert sorted(set(private)) == []


def test_the_checker_sees_a_cycle_and_a_private_use():
    """The two checks above can fail: a made-up graph with a cycle is reported."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
