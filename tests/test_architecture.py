"""The layout is the architecture: services never import each other (they talk HTTP), and the
shared library never imports a service or the orchestrator, not even lazily inside a function
(the CLI entry point loads the services' commands with importlib, by name)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_services_do_not_import_other_services_or_the_orchestrator():
    offenders = []
    for service in sorted(p for p in (ROOT / "services").iterdir() if (p / "__init__.py").is_file()):
        for path in service.rglob("*.py"):
            for name in _imports(path):
                parts = name.split(".")
                other_service = parts[0] == "services" and len(parts) > 1 and parts[1] != service.name
                if other_service or parts[0] == "orchestrator":
                    offenders.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not offenders, "\n".join(offenders)


def test_the_shared_library_imports_no_service():
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in (ROOT / "phoenix").rglob("*.py")
        for name in _imports(path)
        if name.split(".")[0] in ("services", "orchestrator")
    ]
    assert not offenders, "\n".join(offenders)


def test_the_entry_point_finds_the_services_commands_by_name():
    import typer

    from phoenix import cli

    assert "services.simulator.cli" in cli.SERVICE_CLIS
    root = typer.main.get_command(cli.app)
    assert {"annotate", "up", "serve", "demos", "tasks", "train", "eval", "data"} <= set(root.commands)
    assert {"simulator", "policy", "mpm"} <= set(root.commands["serve"].commands)
    assert set(root.commands["demos"].commands) == {"collect", "inspect", "relabel", "subset"}
    assert set(root.commands["tasks"].commands) == {"list", "render"}
