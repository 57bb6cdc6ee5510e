"""The import graph runs one way (docs/design.md §1): cli on top, then apps, train, the
models / losses / evaluate / viz layer, then data and the small shared modules, with
flowdepth_ops below everything. Imports are read with ``ast`` (those inside functions too), so
a lazy import cannot hide an upward arrow."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Layer of each part of flowdepth (its first sub-package or module): a part imports parts of
# lower layers, or of its own layer without a cycle (evaluate uses models, never the reverse).
LAYERS = {
    "cli": 5,
    "__main__": 5,
    "apps": 4,
    "train": 3,
    "models": 2,
    "losses": 2,
    "evaluate": 2,
    "viz": 2,
    "data": 1,
    "geometry": 1,
    "arrays": 1,
    "inference": 1,
    "progress": 1,
    "__init__": 0,  # flowdepth/__init__.py: the version only
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """Absolute names of every flowdepth / flowdepth_ops module ``path`` imports."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # `from . import x` / `from .pkg import mod`: the imported names may be modules
            found.update(f"{target}.{alias.name}" for alias in node.names)
    return {m for m in found if m.split(".")[0] in ("flowdepth", "flowdepth_ops")}


def part(module: str) -> str:
    """flowdepth.train.stages -> "train"; flowdepth -> "__init__"; flowdepth_ops.* -> "ops"."""
    pieces = module.split(".")
    if pieces[0] == "flowdepth_ops":
        return "ops"
    return pieces[1] if len(pieces) > 1 else "__init__"


def package_files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_every_part_of_flowdepth_has_a_layer():
    parts = {part(module_name(path)) for path in package_files("flowdepth")}
    assert parts <= set(LAYERS), f"give these a layer in LAYERS: {sorted(parts - set(LAYERS))}"


@pytest.mark.parametrize("path", package_files("flowdepth"), ids=lambda p: module_name(p))
def test_flowdepth_imports_only_its_own_layer_or_below(path):
    here = part(module_name(path))
    upward = [
        target
        for target in sorted(imported_modules(path))
        if part(target) != "ops"
        and part(target) != here
        and LAYERS.get(part(target), -1) > LAYERS[here]
        and not (here == "__main__" and part(target) == "cli")
    ]
    assert not upward, f"{module_name(path)} (layer {here}) imports {upward}"


def test_no_two_parts_of_flowdepth_import_each_other():
    arrows = {
        (part(module_name(path)), part(target))
        for path in package_files("flowdepth")
        for target in imported_modules(path)
        if target.startswith("flowdepth.")
    }
    both_ways = sorted((a, b) for a, b in arrows if a < b and (b, a) in arrows)
    assert not both_ways, f"parts importing each other: {both_ways}"


@pytest.mark.parametrize("path", package_files("flowdepth_ops"), ids=lambda p: module_name(p))
def test_flowdepth_ops_imports_nothing_of_flowdepth(path):
    wrong = [m for m in sorted(imported_modules(path)) if m.split(".")[0] == "flowdepth"]
    assert not wrong, f"{module_name(path)} imports {wrong}"


def test_only_the_command_line_imports_the_apps():
    importers = []
    for path in package_files("flowdepth") + sorted((ROOT / "benchmarks").glob("*.py")):
        if path.parent.name == "apps" or path.name in ("cli.py",):
            continue
        if any(part(m) == "apps" for m in imported_modules(path) if m.startswith("flowdepth.")):
            importers.append(str(path.relative_to(ROOT)))
    assert not importers, f"import flowdepth.evaluate / flowdepth.inference instead: {importers}"


def test_benchmark_modules_do_not_import_each_other_in_a_cycle():
    scripts = {path.stem: path for path in (ROOT / "benchmarks").glob("*.py")}
    graph = {}
    for stem, path in scripts.items():
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names.add(node.module or "")
        graph[stem] = names & set(scripts)
    cycles = sorted((a, b) for a in graph for b in graph[a] if a < b and a in graph[b])
    assert not cycles, f"benchmark modules importing each other: {cycles}"
