"""Imports only go down the layers of docs/design.md, lazy (function-level) imports included."""

import ast
from pathlib import Path

import beacon_rl

# lowest first; a module may import its own layer and those before it
LAYERS = (
    "heap",  # process set-up (glibc's malloc), below everything: imports nothing of beacon_rl
    "seeding",
    "files",
    "devices",  # devices.resolve_device: a device name (--device, device=) to a torch.device
    "envs",
    "fast",  # the fast twins (filter kernels, the U-Net's dense path, flat parameters) of code in the layers above
    "transforms",
    "modules",
    "data",
    "trainers",
    "experts",  # scripted demonstrators and the teleop GUI: what a task carries (tasks/)
    "tasks",
    "experiments",
    "cli",
)
PACKAGE = Path(beacon_rl.__file__).parent
DESIGN = PACKAGE.parent / "docs" / "design.md"


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if parts[0] == "beacon_rl" and len(parts) > 1 and parts[1] in LAYERS else None


def upward_imports(root: Path = PACKAGE) -> list[str]:
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).with_suffix("")
        own = _layer(".".join(rel.parts))
        if own is None:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                layer = _layer(name)
                if layer is not None and layer > own:
                    found.append(f"{rel}: imports {name} ({LAYERS[layer]} is above {LAYERS[own]})")
    return found


def test_no_module_imports_a_higher_layer():
    assert upward_imports() == []


def test_the_check_sees_an_upward_import(tmp_path):
    (tmp_path / "beacon_rl" / "envs").mkdir(parents=True)
    (tmp_path / "beacon_rl" / "envs" / "bad.py").write_text("def f():\n    from beacon_rl.cli import main\n")
    assert upward_imports(tmp_path / "beacon_rl") == ["beacon_rl/envs/bad: imports beacon_rl.cli (cli is above envs)"]


def test_the_design_notes_list_the_enforced_layers():
    assert " < ".join(LAYERS) in DESIGN.read_text()
