"""The public API at the package top, and the one-way order of the pipeline's rooms."""

from __future__ import annotations

import ast
import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

import uwb2mav

PACKAGE = Path(uwb2mav.__file__).parent

SHARED = {"errors", "ranges", "stats", "signals", "tomlcheck", "plots"}
"""The small shared modules every room may import."""

ALLOWED: dict[str, set[str]] = {
    "shared": {"shared"},
    "network": {"shared"},
    "ble": {"shared", "network", "ble"},
    "solver": {"shared", "network", "solver"},
    "io": {"shared", "network", "ble", "solver", "io"},
    "mavlink": {"shared", "network", "solver", "mavlink"},
    "bridge_config": {"shared", "network", "solver", "mavlink"},
    "report": {"shared", "network", "solver", "io"},
    "bridge": {"shared", "network", "ble", "io", "solver", "mavlink", "bridge_config"},
    "mission": {"shared", "network"},
    "flight_setpoints": {"shared"},
    "flight": {"shared", "network", "ble", "io", "solver", "mavlink", "bridge_config", "bridge", "mission",
               "flight_setpoints"},
}
"""Room -> rooms it may import. ``cli`` and ``commands`` may import everything."""


def room_of(module: str) -> str:
    parts = module.split(".")
    assert parts[0] == "uwb2mav"
    if len(parts) == 1:
        return "top"
    head = parts[1]
    if head in SHARED:
        return "shared"
    if head in ("cli", "commands"):
        return "commands"
    return head


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute, at any depth in the file (lazy imports included)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            for alias in node.names:
                candidate = f"{target}.{alias.name}"
                if importlib.util.find_spec(target) is not None and _is_module(candidate):
                    found.add(candidate)
    return found


def _is_module(dotted: str) -> bool:
    try:
        return importlib.util.find_spec(dotted) is not None
    except (ImportError, ValueError):
        return False


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def test_every_public_name_imports_and_has_a_docstring() -> None:
    assert len(uwb2mav.__all__) == len(set(uwb2mav.__all__))
    for name in uwb2mav.__all__:
        if name == "__version__":
            assert isinstance(uwb2mav.__version__, str)
            continue
        value = getattr(uwb2mav, name)
        doc = inspect.getdoc(value)
        assert doc and len(doc) > 10, f"uwb2mav.{name} has no docstring"


def test_the_readme_api_is_exported() -> None:
    for name in ("solve", "crlb", "Localizer", "Solution", "NodeFlag", "solve_batch", "load_network", "Network",
                 "open_source", "Bridge", "load_bridge_config"):
        assert name in uwb2mav.__all__


def test_unknown_attribute_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no_such_name"):
        uwb2mav.no_such_name  # noqa: B018


def test_import_is_light() -> None:
    code = "import sys, uwb2mav; print(sorted(m for m in ('pymavlink', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_py_typed_is_shipped() -> None:
    assert (PACKAGE / "py.typed").is_file()


def test_rooms_import_only_downward() -> None:
    modules = project_modules()
    bad = []
    for name, path in modules.items():
        room = room_of(name)
        if room in ("top", "commands"):
            continue
        allowed = ALLOWED[room]
        for target in imports_of(path):
            if target.split(".")[0] != "uwb2mav" or target == "uwb2mav":
                continue
            if room_of(target) not in allowed:
                bad.append(f"{name} ({room}) imports {target} ({room_of(target)})")
    assert not bad, "\n".join(bad)


def test_sitl_is_imported_only_by_demo_and_replay() -> None:
    importers = set()
    for name, path in project_modules().items():
        if any(t.split(".")[0] == "sitl" for t in imports_of(path)):
            importers.add(name)
    assert importers <= {"uwb2mav.commands.demo", "uwb2mav.commands.replay"}, importers


def test_no_import_cycles() -> None:
    modules = project_modules()
    # The top package's imports are lazy (PEP 562) or for type checkers only, so it is left out.
    graph = {name: {t for t in imports_of(path) if t in modules and t not in (name, "uwb2mav")}
             for name, path in modules.items() if name != "uwb2mav"}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node)


def test_all_lists_exactly_the_lazy_names() -> None:
    assert set(uwb2mav.__all__) - {"__version__"} == set(uwb2mav._API)
