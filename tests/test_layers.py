"""The layering of docs/architecture.md, as import-linter contracts (pyproject.toml): the suite
fails when a module imports across a layer the wrong way, or one role imports another; and
no module imports another package's private module."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_the_layering_contracts_hold(capsys, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)
    code = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True,
                        no_logo=True)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "4 kept, 0 broken" in out


@pytest.mark.parametrize("where, line, broken", [
    ("swarm/apps/intruder.py", "from swarm.engines import inprocess",
     "through the engine registry"),
    ("swarm/engines/batch_helper.py", "import swarm.engines.inprocess",
     "Engines never import each other"),
    ("swarm/roles/monitor/intruder.py", "import agents.agent", "Roles never import each other"),
])
def test_a_contract_bites(tmp_path, where, line, broken) -> None:
    """A copy of the tree with one import that a contract forbids: that contract breaks.
    (batch_helper: a module of the batch engine's, as swarm.engines.batch is one module.)"""
    import shutil

    for name in ("swarm", "agents", "world"):
        shutil.copytree(ROOT / name, tmp_path / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.c"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    target = tmp_path / where
    if where.startswith("swarm/engines/batch_helper"):  # the batch engine as a package
        pkg = tmp_path / "swarm/engines/batch"
        pkg.mkdir()
        (tmp_path / "swarm/engines/batch.py").rename(pkg / "__init__.py")
        target = pkg / "helper.py"
    target.write_text(line + "\n")
    # a fresh interpreter, which finds the copy first (this one has imported the tree)
    run = "import sys; from importlinter.cli import lint_imports; " \
          "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))"
    proc = subprocess.run([sys.executable, "-c", run], cwd=tmp_path, capture_output=True,
                          text=True, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert broken in proc.stdout.split("Broken contracts")[-1], proc.stdout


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


#: Functions allowed past 80 lines, with the reason (docs/architecture.md, "Layers and
#: folders"): none today.
LONG_FUNCTIONS: dict[str, str] = {}


def test_no_module_over_600_lines_and_no_function_over_80() -> None:
    """What a reader meets in one sitting: a module under 600 lines, a function under 80."""
    too_long = []
    for package in ("swarm", "agents", "world"):
        for path in sorted((ROOT / package).rglob("*.py")):
            src = path.read_text()
            name = str(path.relative_to(ROOT))
            if src.count("\n") > 600:
                too_long.append(f"{name}: {src.count(chr(10))} lines")
            for node in ast.walk(ast.parse(src)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > 80 and f"{name}:{node.name}" not in LONG_FUNCTIONS:
                        too_long.append(f"{name}: {node.name}() {lines} lines")
    assert not too_long, too_long
