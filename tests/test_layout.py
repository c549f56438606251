"""The package's shape: layers that only import downwards, an independent oracle, declared public names.

Read from the source with ``ast``, not by importing: what is checked is what the files say.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import jaxdelay
from jaxdelay import options, protocol
from jaxdelay.loop import controllers

PACKAGE = Path(jaxdelay.__file__).parent
ROOT = PACKAGE.parent

#: Layer of each top-level module or subpackage of jaxdelay: a module may import from its own layer or below.
LAYERS = {
    "_version": 0,
    "_validate": 0,
    "_xla": 0,
    "options": 0,
    "protocol": 0,
    "model": 1,
    "loop": 2,
    "study": 3,
    "falsify": 4,
    "testing": 4,
    "plots": 4,
    "report": 5,
    "cli": 5,
    "__main__": 5,
    "__init__": 5,
}


def modules():
    """``(dotted name, path)`` of every module of the package."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def layer(dotted: str) -> int:
    parts = dotted.split(".")
    return LAYERS["__init__"] if len(parts) == 1 else LAYERS[parts[1]]


def imported(path: Path) -> list[tuple[str, int]]:
    """``(module, line)`` of every jaxdelay module ``path`` imports (``from jaxdelay import x`` counts as
    ``jaxdelay.x`` when x is a module, else as the package root)."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names if alias.name.split(".")[0] == "jaxdelay"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "jaxdelay":
            if node.module == "jaxdelay":
                for alias in node.names:
                    as_module = PACKAGE / alias.name
                    is_module = as_module.is_dir() or as_module.with_suffix(".py").exists()
                    found.append((f"jaxdelay.{alias.name}" if is_module else "jaxdelay", node.lineno))
            else:
                found.append((node.module, node.lineno))
    return found


ALL = list(modules())

#: The modules that may import the oracle, and why: none of them computes a result with it.
ORACLE_USERS = {
    "jaxdelay": "re-exports it",
    "jaxdelay.falsify.worst": "re-runs every plant the search found through it, to confirm the kernel's value",
}


def test_every_module_has_a_layer():
    for dotted, _ in ALL:
        if dotted != "jaxdelay.reference":
            layer(dotted)  # KeyError: a new top-level module needs a layer in LAYERS


@pytest.mark.parametrize(
    "dotted, path",
    [m for m in ALL if m[0] != "jaxdelay.reference"],
    ids=[m[0] for m in ALL if m[0] != "jaxdelay.reference"],
)
def test_no_module_imports_from_a_layer_above_it(dotted, path):
    own = layer(dotted)
    for target, line in imported(path):
        if target == "jaxdelay.reference":  # the oracle: no module computes with it
            assert dotted in ORACLE_USERS, f"{path}:{line}: {dotted} uses the oracle it is tested against"
            continue
        assert layer(target) <= own, f"{path}:{line}: {dotted} (layer {own}) imports {target} (layer {layer(target)})"


def test_the_reference_imports_nothing_of_jaxdelay():
    path = PACKAGE / "reference.py"
    assert imported(path) == [], "jaxdelay.reference is the independent oracle: it may not import the package"


def test_the_settings_layer_does_not_import_jax():
    for name in ("options", "_validate", "_version"):
        tree = ast.parse((PACKAGE / f"{name}.py").read_text())
        roots = {
            alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names
        }
        roots |= {
            node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
        }
        assert "jax" not in roots and "jaxlib" not in roots, name


@pytest.mark.parametrize("dotted, path", ALL, ids=[m[0] for m in ALL])
def test_every_public_module_declares_all_and_defines_it(dotted, path):
    if any(part.startswith("_") for part in dotted.split(".")[1:]) or dotted.endswith("__main__"):
        return
    tree = ast.parse(path.read_text())
    declared = [
        node
        for node in tree.body
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets)
    ]
    if dotted in ("jaxdelay.model", "jaxdelay.loop", "jaxdelay.study"):  # namespace docstrings only
        assert not declared and all(isinstance(node, ast.Expr) for node in tree.body), dotted
        return
    assert declared, f"{dotted} has no __all__"
    module = __import__(dotted, fromlist=["_"])
    for name in module.__all__:
        assert hasattr(module, name), f"{dotted}.__all__ names {name!r}, which it does not define"


def _private_uses(path: Path) -> list[str]:
    """``module._name`` attribute reads and ``from jaxdelay.m import _name`` imports of a jaxdelay module's
    private names in ``path`` (the package's private modules ``_validate``, ``_xla``, ``_version`` are
    internal to it, not private names)."""
    tree = ast.parse(path.read_text())
    aliases = {}  # local name -> jaxdelay module it is bound to
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("jaxdelay"):
                    aliases[alias.asname or alias.name.split(".")[0]] = alias.asname and alias.name or "jaxdelay"
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxdelay"):
            for alias in node.names:
                if (
                    alias.name.startswith("_")
                    and not alias.name.startswith("__")
                    and alias.name not in ("_validate", "_xla", "_version")
                ):
                    bad.append(f"{path.name}:{node.lineno} imports {node.module}.{alias.name}")
                else:
                    aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            if (
                node.attr.startswith("_")
                and not node.attr.startswith("__")
                and node.attr not in ("_validate", "_xla", "_version", "_fields", "_replace", "_asdict", "_make")
            ):
                bad.append(f"{path.name}:{node.lineno} reads {aliases[node.value.id]}.{node.attr}")
    return bad


def test_no_private_name_is_used_outside_its_module():
    files = (
        [path for _, path in ALL]
        + sorted((ROOT / "tests").glob("*.py"))
        + sorted((ROOT / "benchmarks").glob("*.py"))
        + sorted((ROOT / "analyses").glob("*.py"))
    )
    bad = [use for path in files for use in _private_uses(path)]
    assert not bad, "\n".join(bad)


def test_the_controllers_the_settings_name_are_the_ones_the_kernel_has():
    """Every built-in name resolves to a Controller of that name in jaxdelay.loop.controllers, reading the
    [regulator] keys the settings layer lets it have."""
    assert set(options.CONTROLLER_OPTIONS) == set(options.CONTROLLERS)
    defined = {c.name: c for c in vars(controllers).values() if isinstance(c, protocol.Controller)}
    assert set(defined) == set(options.CONTROLLERS)
    for name in options.CONTROLLERS:
        assert protocol.resolve_controller(name) is defined[name]
        assert defined[name].regulator_options == options.CONTROLLER_OPTIONS[name]


def test_the_public_api_keeps_every_name_it_had():
    before = {
        "OUTCOMES",
        "DiscretePlant",
        "RegulatorConfig",
        "Results",
        "Summary",
        "SweepSpec",
        "Trajectory",
        "default_spec",
        "delay_bound_steps",
        "discretize",
        "load_results",
        "merge",
        "paper",
        "reference",
        "run_sweep",
        "simulate",
        "use_cpu_devices",
    }
    assert before <= set(jaxdelay.__all__)
    for name in jaxdelay.__all__:
        assert hasattr(jaxdelay, name), name
