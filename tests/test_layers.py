"""The layering of docs/architecture.md, over every import a module makes (top-level, inside
functions and under ``TYPE_CHECKING`` alike, relative imports resolved):

- the method (``pldmm_offline``) imports nothing of the framework (``pldmm``);
- the lake (``pldmm.lake``, folder ``lake/``) imports neither the method nor the layers above;
- the pipeline layer (``pldmm.engine``, ``pldmm.stages``, ``pldmm.report``, ``pldmm.api``,
  ``pldmm.sharing``) never imports the CLI or the benchmarks;
- the benchmarks (``pldmm.bench``) never import the CLI, and nothing but the CLI imports them;
- the method package has no import cycle.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {  # import name -> source folder (pyproject.toml's package-dir)
    "pldmm_offline": ROOT / "pldmm_offline",
    "pldmm.lake": ROOT / "lake",
    "pldmm.cli": ROOT / "cli",
    "pldmm": ROOT / "pldmm",
}


def modules() -> dict[str, Path]:
    """Every module of the two import names, by dotted name."""
    out = {}
    for name, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join((name, *parts))] = path
    return out


MODULES = modules()


def layer(module: str) -> str:
    for prefix, name in (
        ("pldmm_offline", "method"),
        ("pldmm.lake", "lake"),
        ("pldmm.cli", "cli"),
        ("pldmm.bench", "bench"),
        ("pldmm", "pipelines"),
    ):
        if module == prefix or module.startswith(prefix + "."):
            return name
    return "external"


FORBIDDEN = {  # layer -> the layers it may not import
    "method": {"lake", "pipelines", "bench", "cli"},
    "lake": {"method", "pipelines", "bench", "cli"},
    "pipelines": {"bench", "cli"},
    "bench": {"cli"},
    "cli": set(),
}


def imports(module: str) -> set[str]:
    """The modules ``module`` imports (a ``from package import name`` that names a submodule
    counts as that submodule)."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES}
    out.discard(module)  # a package's __init__ importing its own submodules
    return out


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down_only(module):
    bad = {m for m in imports(module) if layer(m) in FORBIDDEN[layer(module)]}
    assert not bad, f"{module} ({layer(module)}) imports {sorted(bad)}"


def test_the_layers_are_found():
    assert {layer(m) for m in MODULES} == set(FORBIDDEN)


def cycles(names: set[str]) -> list[list[str]]:
    """The import cycles among ``names`` (strongly connected components of two or more, or a
    module that imports itself), by Tarjan's algorithm."""
    graph = {m: sorted(imports(m) & names) for m in names}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(m):
        index[m] = low[m] = len(index)
        stack.append(m)
        for n in graph[m]:
            if n not in index:
                visit(n)
                low[m] = min(low[m], low[n])
            elif n in stack:
                low[m] = min(low[m], index[n])
        if low[m] == index[m]:
            component = []
            while True:
                n = stack.pop()
                component.append(n)
                if n == m:
                    break
            if len(component) > 1 or m in graph[m]:
                found.append(sorted(component))

    for m in sorted(names):
        if m not in index:
            visit(m)
    return found


def test_the_method_package_has_no_import_cycle():
    method = {m for m in MODULES if layer(m) == "method"}
    assert cycles(method) == []


def test_the_cycle_finder_finds_a_cycle(tmp_path, monkeypatch):
    """The check above can fail: two modules that import each other are one cycle."""
    (tmp_path / "a.py").write_text("from pldmm_offline import b\n")
    (tmp_path / "b.py").write_text("def f():\n    import pldmm_offline.a\n")
    monkeypatch.setitem(MODULES, "pldmm_offline.a", tmp_path / "a.py")
    monkeypatch.setitem(MODULES, "pldmm_offline.b", tmp_path / "b.py")
    assert cycles({"pldmm_offline.a", "pldmm_offline.b"}) == [
        ["pldmm_offline.a", "pldmm_offline.b"]
    ]


IMPLEMENTATIONS = {  # package -> its implementation modules, which only its registry imports
    "pldmm_offline.methods": {"pldmm", "ablations", "cadm", "persim"},
    "pldmm_offline.omrl": {"focal", "macaw", "merpo"},
}
BUILDS_ON = {("pldmm_offline.methods.ablations", "pldmm_offline.methods.pldmm")}  # subclasses


@pytest.mark.parametrize("module", sorted(MODULES))
def test_only_the_registries_import_implementations(module):
    implementations = {f"{p}.{m}" for p, ms in IMPLEMENTATIONS.items() for m in ms}
    registries = {f"{p}.registry" for p in IMPLEMENTATIONS}
    if module in registries:
        return
    bad = {m for m in imports(module) & implementations if (module, m) not in BUILDS_ON}
    assert not bad, f"{module} imports implementations {sorted(bad)} (use its registry)"


def test_the_registries_import_every_implementation():
    for package, names in IMPLEMENTATIONS.items():
        assert {f"{package}.{n}" for n in names} <= imports(f"{package}.registry")


@pytest.mark.parametrize("shared", ["pldmm_offline.offpolicy", "pldmm_offline.ensemble"])
def test_the_shared_networks_import_no_algorithm(shared):
    algorithms = {"pldmm_offline.combo", "pldmm_offline.ppo", "pldmm_offline.planning"} | {
        m for m in MODULES if m.startswith(("pldmm_offline.methods", "pldmm_offline.omrl"))
    }
    assert not imports(shared) & algorithms


def test_only_the_cli_imports_the_benchmarks():
    users = {m for m in MODULES if any(layer(i) == "bench" for i in imports(m))}
    assert {layer(m) for m in users} <= {"cli", "bench"}


LONG = 500  # lines: past this a module is probably two concepts (DESIGN.md)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_a_long_module_says_why_it_is_one_concept(module):
    path = MODULES[module]
    if len(path.read_text().splitlines()) <= LONG:
        return
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    assert "One concept, one module:" in doc, f"{module} has over {LONG} lines: split it or say why"
