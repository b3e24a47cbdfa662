"""The layering of docs/architecture.md, as import-linter contracts (pyproject.toml): the suite
fails when a module imports across a layer the wrong way, or one role imports another; and
no module imports another package's private module."""

from __future__ import annotations

import ast
from pathlib import Path

from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_the_layering_contracts_hold(capsys, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)
    code = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True,
                        no_logo=True)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "2 kept, 0 broken" in out


def test_no_private_module_of_a_library_is_imported() -> None:
    """The code uses the public API of what it depends on: no ``x._y`` of another package
    (the CLI read typer's vendored click, typer._click, which moves between typer versions)."""
    own = ("swarm", "agents", "world")
    found = []
    for path in sorted(p for package in own for p in (ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            else:
                continue
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {name}" for name in names
                      if name.split(".")[0] not in own
                      and any(part.startswith("_") and not part.startswith("__")
                              for part in name.split("."))]
    assert not found, found
