"""The server's modules import one way: no import cycle among them (the routes import the
console, the app imports the routes, nothing imports back), and importing them opens no
port and starts no thread."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

SERVER = Path(__file__).resolve().parents[2] / "server"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SERVER.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(SERVER.rglob("*.py"))}


def _type_checking_only(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(path: Path, name: str) -> set[str]:
    """The server modules ``path`` imports anywhere (module level or inside a function:
    both run), except under ``if TYPE_CHECKING:``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if _type_checking_only(node):
            continue
        stack.extend(ast.iter_child_nodes(node))
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in MODULES else base)
    return {m for m in found if m in MODULES and m != name}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (its modules in import order), or ``None``."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def test_the_graph_sees_the_imports_that_matter() -> None:
    """Not vacuous: the edges of the layering are found."""
    graph = {name: _imports(path, name) for name, path in MODULES.items()}
    assert "server.console" in graph["server.routes.setpoint"]
    assert "server.routes" in graph["server.app"]
    assert "server.loop" in graph["server.console"]
    assert "server.api" not in MODULES  # split into server.routes


def test_the_cycle_finder_finds_the_old_cycle() -> None:
    old = {"server.api": {"server.app"}, "server.app": {"server.api", "server.loop"}}
    assert _cycle({**old, "server.loop": set()}) == ["server.api", "server.app", "server.api"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_there_is_no_import_cycle_among_server_modules() -> None:
    graph = {name: _imports(path, name) for name, path in MODULES.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])
    # Nothing below the app imports it back (the cycle that was: api -> app -> api).
    assert not [
        name for name, deps in graph.items() if "server.app" in deps and name not in ("server.cli",)
    ]


_PROBE = """
import importlib, json, socket, sys, threading
opened = []
for name in ("bind", "listen", "connect"):
    original = getattr(socket.socket, name)
    def spy(self, *args, _name=name, _original=original):
        opened.append(f"{_name}{args}")
        return _original(self, *args)
    setattr(socket.socket, name, spy)
before = threading.active_count()
for module in json.loads(sys.argv[1]):
    importlib.import_module(module)
import server.app
from server.settings import Settings
server.app.create_app(Settings(token="t" * 20, record=False))  # built, not started
print(json.dumps({"opened": opened, "threads": threading.active_count() - before}))
"""


def test_importing_the_server_opens_no_port_and_starts_no_thread() -> None:
    """Every server module in one fresh interpreter (and an app built, not started): no
    socket bound, listening or connecting, no thread."""
    names = sorted(MODULES)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(names)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
        cwd=SERVER.parent,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == {"opened": [], "threads": 0}, result
