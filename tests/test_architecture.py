"""The layering of the packages, checked on their source (every import, also inside functions).

* no import circle among the modules of ``synth`` and ``adapt``;
* ``synth`` never imports ``adapt`` (the renderer knows nothing of matchers);
* the folders of ``adapt`` are the layers of docs/architecture.md (:data:`LAYERS`): every module
  lives in a layer's folder (only the command line and the API at the package root), and imports
  only from its own layer and the ones below it;
* only the command line imports ``adapt.cli``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Package -> its layer (docs/architecture.md); the modules at adapt's root are the top layer.
LAYERS = {
    "synth": 0,
    "adapt.core": 1,
    "adapt.features": 1,
    "adapt.models": 1,
    "adapt.pairs": 2,
    "adapt.training": 2,
    "adapt.evaluation": 2,
    "adapt.jobs": 3,
    "adapt.studies": 4,
}
#: The top layer: the package root's modules.
TOP = 5
ROOT_MODULES = {"adapt", "adapt.__main__", "adapt.api", "adapt.cli"}


def layer_of(module: str) -> int:
    """The layer of a module: that of the package folder it lives in, else the top."""
    for package, layer in LAYERS.items():
        if module == package or module.startswith(package + "."):
            return layer
    return TOP


def modules() -> dict[str, Path]:
    out = {}
    for pkg in ("synth", "adapt"):
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (absolute and relative, at any depth)."""
    mods = modules()

    def resolve(name: str) -> str | None:
        while name:
            if name in mods:
                return name
            name = name.rpartition(".")[0]
        return None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        package = m if f.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" for a in node.names] + [base]
            for t in targets:
                r = resolve(t)
                if r and r != m:
                    graph[m].add(r)
    # a module's import of its own package's __init__ (for a sibling) is not a dependency on
    # the siblings the __init__ re-exports; keep it, cycles through __init__ count too
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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


def _package_init(m: str) -> bool:
    return (ROOT / Path(*m.split(".")) / "__init__.py").is_file()


def test_no_import_circle():
    graph = import_graph()
    # a package __init__ that re-exports its submodules is not a circle with them
    pruned = {
        m: {t for t in deps if not (_package_init(t) and m.startswith(t + "."))}
        for m, deps in graph.items()
    }
    assert cycles(pruned) == []


def test_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_synth_knows_nothing_of_adapt():
    bad = {m: sorted(d for d in deps if d.startswith("adapt"))
           for m, deps in import_graph().items() if m.startswith("synth")}  # fmt: skip
    assert {m: d for m, d in bad.items() if d} == {}


def test_every_module_lives_in_a_layer_folder():
    at_root = {m for m in modules() if m.startswith("adapt") and layer_of(m) == TOP}
    assert at_root <= ROOT_MODULES, f"put {sorted(at_root - ROOT_MODULES)} in a layer's folder"
    folders = {p.name for p in (ROOT / "adapt").iterdir() if (p / "__init__.py").is_file()}
    assert {f"adapt.{f}" for f in folders} == {k for k in LAYERS if k.startswith("adapt.")}


def upward_imports(graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """Module -> what it imports from a higher layer (the package ``adapt`` itself excepted:
    its lazy re-exports are the API's)."""
    out = {}
    for m, deps in graph.items():
        up = sorted(d for d in deps if layer_of(d) > layer_of(m) and d != "adapt")
        if up:
            out[m] = up
    return out


def test_a_module_imports_only_its_layer_and_below():
    assert upward_imports(import_graph()) == {}


def test_layer_check_sees_an_upward_import():
    graph = {
        "adapt.pairs.rendered": {"adapt.jobs.finetune", "adapt.core.device"},
        "adapt.jobs.finetune": {"adapt.pairs.rendered"},
        "synth.render": {"adapt.cli"},
    }
    assert upward_imports(graph) == {"adapt.pairs.rendered": ["adapt.jobs.finetune"],
                                     "synth.render": ["adapt.cli"]}  # fmt: skip


def test_only_the_command_line_imports_the_cli():
    users = sorted(m for m, deps in import_graph().items() if "adapt.cli" in deps)
    assert set(users) <= {"adapt.__main__"}
