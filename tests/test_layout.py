"""The layout keeps its floors: imports only point down, with no circle; mpi/ knows nothing of what is
trained; the master and the workers know nothing of each other, and only train.py knows them both."""

import ast
import os

from conftest import ROOT

PACKAGES = ("training", "mpi")


def project_modules():
    """{dotted name: path} of the repository's own modules (the top level, training/, mpi/)."""
    modules = {}
    for directory in ("",) + PACKAGES:
        for entry in sorted(os.listdir(os.path.join(ROOT, directory))):
            if entry.endswith(".py"):
                name = entry[:-3] if entry != "__init__.py" else None
                dotted = ".".join(part for part in (directory, name) if part)
                if dotted:
                    modules[dotted] = os.path.join(ROOT, directory, entry)
    return modules


def imports_of(path, modules):
    """The project modules `path` imports, anywhere in it (a function's own imports count too)."""
    with open(path, encoding="utf-8") as stream:
        tree = ast.parse(stream.read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + ["%s.%s" % (node.module, alias.name) for alias in node.names]
        else:
            continue
        found.update(name for name in names if name in modules)
    return found


def import_graph():
    modules = project_modules()
    return {name: imports_of(path, modules) - {name} for name, path in modules.items()}


def test_the_import_graph_has_no_circle():
    graph = import_graph()
    state = {}

    def visit(module, trail):
        if state.get(module) == "done":
            return
        assert state.get(module) != "open", "import circle: " + " -> ".join(trail + [module])
        state[module] = "open"
        for imported in sorted(graph[module]):
            if imported in graph:
                visit(imported, trail + [module])
        state[module] = "done"

    for module in sorted(graph):
        visit(module, [])


def test_the_floors_import_only_downwards():
    graph = import_graph()
    for module, imported in graph.items():
        if module.startswith("mpi"):
            assert not {name for name in imported if name.split(".")[0] in ("training", "model", "config", "es", "train")}, \
                (module, imported)
    assert "training.worker" not in graph["training.master"] and "training.master" not in graph["training.worker"]
    for module, imported in graph.items():
        if {"training.master", "training.worker"} & imported:
            assert module == "train", module
    assert all("train" not in imported for imported in graph.values())  # the entry is no one's library
    assert len(open(os.path.join(ROOT, "train.py")).read().splitlines()) <= 200
