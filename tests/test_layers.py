"""The layers of docs/architecture.md hold: the import graph of ``slrigid`` (with
``slrigid.factors``), read from the source at module and function level, has no cycle, and
no module imports from a layer above its own."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: lowest first; a module may import from its own layer or any layer below it
LAYERS = (
    ("foundation", ("slrigid.errors", "slrigid.geometry", "slrigid.stats")),
    ("factors", ("slrigid.factors",)),
    ("model", ("slrigid.model",)),
    ("io", ("slrigid.io",)),
    ("sim", ("slrigid.sim",)),
    ("graph", ("slrigid.graph",)),
    ("init", ("slrigid.init",)),
    ("solve", ("slrigid.solve",)),
    ("driver", ("slrigid.driver",)),
    ("analysis", ("slrigid.analysis",)),
    ("cli", ("slrigid.cli",)),
    ("api", ("slrigid",)),
)

#: other words for a layer's name in a module's first docstring line
ALIASES = ("initialiser", "i/o", "simulation", "command-line", "api")


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Module name -> source file, for ``slrigid/`` and ``factors/`` (shipped as
    ``slrigid.factors``)."""
    out = {}
    for top, pkg in (("slrigid", ["slrigid"]), ("factors", ["slrigid", "factors"])):
        for path in sorted((root / top).rglob("*.py")):
            parts = pkg + list(path.relative_to(root / top).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The slrigid modules that ``name`` imports anywhere in its source (module level and
    inside functions): ``from X import y`` counts ``X.y`` when that is a module, else ``X``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in known else module
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # import a.b.c: the deepest known module
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def layer_of(name: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    if rank is None:
        raise AssertionError(f"module {name} belongs to no layer: add it to LAYERS and to "
                             "docs/architecture.md")
    return rank


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    files = module_files(root)
    known = set(files)
    return {name: imports_of(name, path, known) for name, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as a list of modules (first = last), or None."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        colour[u] = GREY
        stack.append(u)
        for v in sorted(graph[u]):
            if colour[v] == GREY:
                return stack[stack.index(v):] + [v]
            if colour[v] == WHITE:
                cyc = visit(v)
                if cyc:
                    return cyc
        stack.pop()
        colour[u] = BLACK
        return None

    for u in sorted(graph):
        if colour[u] == WHITE:
            cyc = visit(u)
            if cyc:
                return cyc
    return None


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for u, vs in sorted(graph.items()):
        for v in sorted(vs):
            if layer_of(v) > layer_of(u):
                out.append(f"{u} ({LAYERS[layer_of(u)][0]}) imports {v} ({LAYERS[layer_of(v)][0]})")
    return out


def test_every_module_has_a_layer():
    for name in import_graph():
        layer_of(name)


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_imports_only_go_down():
    up = upward_imports(import_graph())
    assert not up, "upward imports:\n" + "\n".join(up)


def test_each_module_opens_with_its_layer():
    """Each module's docstring opens with one line naming its layer (docs/architecture.md)."""
    names = {n for n, _ in LAYERS} | set(ALIASES)
    bad = []
    for name, path in module_files().items():
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        first = doc.split("\n", 1)[0].lower()
        if not any(f"{n} layer" in first for n in names):
            bad.append(f"{name}: {first!r}")
    assert not bad, "modules whose first docstring line names no layer:\n" + "\n".join(bad)


# ---- the checker itself: it must see what it is there to see
def test_checker_finds_a_cycle_and_an_upward_import(tmp_path):
    for d, files in {"slrigid": {"__init__.py": "", "errors.py": "from .cli import main\n",
                                 "cli.py": "def main():\n    from .errors import X\n"},
                     "factors": {"__init__.py": "from ..model import setup\n"},
                     "slrigid/model": {"__init__.py": "", "setup.py": ""}}.items():
        (tmp_path / d).mkdir(parents=True, exist_ok=True)
        for f, text in files.items():
            (tmp_path / d / f).write_text(text)
    g = import_graph(tmp_path)
    assert g["slrigid.errors"] == {"slrigid.cli"}
    assert g["slrigid.factors"] == {"slrigid.model.setup"}
    assert find_cycle(g) is not None
    up = upward_imports(g)
    assert any(u.startswith("slrigid.errors (foundation) imports slrigid.cli") for u in up)
    assert any(u.startswith("slrigid.factors (factors) imports slrigid.model.setup") for u in up)


@pytest.mark.parametrize("name,layer", [("slrigid.init.ippe", "init"), ("slrigid", "api"),
                                        ("slrigid.factors.lens", "factors")])
def test_layer_of(name, layer):
    assert LAYERS[layer_of(name)][0] == layer
