"""The house rules the tools can check: ruff with the rule set in ruff.toml, the import
contracts in .importlinter (the layers, and who may import torch and rclpy), and no private
name imported from another module."""

import ast
import subprocess
import sys

from conftest import REPO


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "dgn_routing", "test", "benchmarks"],
                          cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_import_contracts_are_kept():
    lint = REPO / ".venv" / "bin" / "lint-imports"
    cmd = [str(lint)] if lint.exists() else [sys.executable, "-c", "from importlinter.cli import lint_imports_command;"
                                             " lint_imports_command()"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0 and "0 broken" in proc.stdout, proc.stdout + proc.stderr


def private_imports(root) -> list[str]:
    """``from <a dgn_routing module> import _name`` anywhere under ``root``: a private name
    used as another module's API."""
    found = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("dgn_routing")):
                found += [f"{path.relative_to(REPO)}:{node.lineno} {a.name}" for a in node.names
                          if a.name.startswith("_") and a.name != "__version__"]
    return found


def test_no_private_name_is_imported_from_another_module():
    assert private_imports(REPO / "dgn_routing") == []


def test_the_private_import_check_finds_one(tmp_path, monkeypatch):
    (tmp_path / "m.py").write_text("from .sim import _hidden\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert private_imports(tmp_path) == ["m.py:1 _hidden"]
