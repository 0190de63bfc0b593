"""Every dependency pyproject.toml declares is imported by the package (no dead install weight)."""

import ast
import re
import tomllib
from pathlib import Path

import beacon_rl

ROOT = Path(beacon_rl.__file__).parent.parent
IMPORT_NAMES = {"pillow": "PIL"}  # distributions imported under another name


def imported_modules(root: Path) -> set[str]:
    found = set()
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module.split(".")[0])
    return found


def test_every_declared_dependency_is_imported():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.match(r"[A-Za-z0-9_.-]+", d)[0].lower() for d in declared}
    assert {IMPORT_NAMES.get(n, n) for n in names} - imported_modules(ROOT / "beacon_rl") == set()
