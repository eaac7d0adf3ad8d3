"""The arrows between the packages point one way (read from the source, imports anywhere in a
module, lazy ones included): the core imports none of the packages above it, the service no
torch, the modules of each package import each other without a cycle, and no module is so long
that it does several jobs (issue #15: at most 600 lines)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imports(package: str) -> dict[str, set[str]]:
    """Every module of ``package`` (dotted name) and the modules it imports (dotted names,
    relative imports resolved), from its source."""
    out: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        is_pkg = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_pkg else parts)
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                found.add(base)
                found |= {f"{base}.{a.name}" for a in node.names}
        out[name] = found
    return out


def _top(names: set[str]) -> set[str]:
    return {n.split(".")[0] for n in names if n}


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("riskmap", {"service", "clients", "model_export", "torch", "fastapi", "uvicorn"}),
        ("service", {"clients", "model_export", "torch"}),
        ("clients", {"service", "model_export", "torch"}),
    ],
)
def test_packages_import_nothing_above_them(package: str, forbidden: set[str]) -> None:
    bad = {m: sorted(_top(deps) & forbidden) for m, deps in imports(package).items()}
    assert not {m: b for m, b in bad.items() if b}


@pytest.mark.parametrize("package", ["riskmap", "service", "clients", "model_export"])
def test_the_modules_of_a_package_have_no_import_cycle(package: str) -> None:
    graph = imports(package)
    modules = set(graph)
    edges = {m: {d for d in deps if d in modules and d != m} for m, deps in graph.items()}
    # a package's __init__ re-exporting its own modules is not a cycle through them
    for m in edges:
        edges[m] = {d for d in edges[m] if not m.startswith(d + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                return [*stack[stack.index(d) :], d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state:
            assert (cycle := visit(m)) is None, " -> ".join(cycle)


MAX_MODULE_LINES = 600


@pytest.mark.parametrize("package", ["riskmap", "service", "clients", "model_export"])
def test_no_module_is_over_600_lines(package: str) -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in sorted((ROOT / package).rglob("*.py"))
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"split these by job: {long}"
