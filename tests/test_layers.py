"""The floors of the house, read from every module's imports.

    common      generic helpers: atomic writes, the error model, options, processes, progress
    wod_e2e     the WOD-E2E format: schema, TFRecord framing, frames, calibrations, shard names
    features    the cache: panorama, encoders, the Zarr and Parquet stores, the manifest, the dataset
    pipeline    the offline stages that fill it (preprocess, slim, inspect) and the synthetic generator
    model       what reads it: the network, training, evaluation, the report, the submission, the demo
    bench       benchmarks
    cli         the roof

The rules, with no exceptions:
1. Each package imports only the floors below it (and itself).
2. The synthetic generator (pipeline.synth) writes the format and stands on it alone.
3. The network (model.network) is torch and the format's constants, nothing else.
4. Nothing imports cli.py (tests aside).
5. No two subpackages import each other, directly or through others.
Imports inside functions count as much as those at the top.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FLOORS = ("common", "wod_e2e", "features", "pipeline", "model", "bench", "cli")  # bottom to top
OURS = (*FLOORS, "tests")
# Rules 2 and 3: packages held below what their floor allows (ours, and outside the standard library).
NARROWER = {"pipeline.synth": ("common", "wod_e2e", "pipeline.synth"),
            "model.network": ("wod_e2e.schema", "model.network")}
THIRD_PARTY = {"model.network": ("torch",)}


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules(root: Path = ROOT) -> dict[str, Path]:
    paths = [root / "cli.py"] + [p for top in OURS if top != "cli" for p in (root / top).rglob("*.py")]
    return {_module_name(p, root): p for p in paths if p.is_file()}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            # `from pipeline.synth import release` imports the module pipeline.synth.release
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def allowed(module: str) -> tuple[str, ...]:
    """The packages of ours `module` may import: the floors up to its own (rule 1), or fewer (2, 3)."""
    narrower = [prefix for prefix in NARROWER if _within(module, prefix)]
    if narrower:
        return NARROWER[max(narrower, key=len)]
    top = module.split(".")[0]
    return OURS if top == "tests" else FLOORS[:FLOORS.index(top) + 1]


def violations(modules: dict[str, Path]) -> dict[str, list[str]]:
    """module -> the modules of ours it imports that its floor does not allow."""
    found = {}
    for module, path in modules.items():
        ours = {name for name in _imports(path) if name.split(".")[0] in OURS}
        # `from model import submission` also names the package `model` itself: only modules count
        ours = {name for name in ours if name in modules and not (modules[name].name == "__init__.py"
                                                                  and any(m.startswith(name + ".") for m in ours))}
        wrong = sorted(name for name in ours if not any(_within(name, prefix) for prefix in allowed(module)))
        if wrong:
            found[module] = wrong
    return found


MODULES = _modules()
VIOLATIONS = violations(MODULES)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_module_imports_only_from_the_floors_below_it(module):
    wrong = VIOLATIONS.get(module)
    assert not wrong, f"{module} imports {wrong}, above its floor (allowed: {', '.join(allowed(module))})"


def test_every_module_stands_on_a_floor():
    assert all(name.split(".")[0] in OURS for name in MODULES)


def test_a_planted_violation_is_caught(tmp_path):
    # The features floor importing the trainer, and the generator importing the cache.
    for package, source in (("features", "from model import train\n"), ("pipeline/synth", "import features.store\n")):
        (tmp_path / package).mkdir(parents=True)
        (tmp_path / package / "planted.py").write_text(source)
    (tmp_path / "cli.py").write_text("")
    modules = {**MODULES, **{name: path for name, path in _modules(tmp_path).items() if name.endswith("planted")}}
    found = violations(modules)
    assert found.get("features.planted") == ["model.train"]
    assert found.get("pipeline.synth.planted") == ["features.store"]


@pytest.mark.parametrize("package", sorted(THIRD_PARTY))
def test_the_network_needs_only_torch(package):
    for module in (m for m in MODULES if _within(m, package)):
        foreign = {name.split(".")[0] for name in _imports(MODULES[module])} - set(OURS) - {"__future__"}
        extra = sorted(name for name in foreign if name not in sys.stdlib_module_names
                       and name not in THIRD_PARTY[package])
        assert not extra, f"{module} imports {extra}; it may use only {THIRD_PARTY[package]} and the standard library"


def test_nothing_imports_the_command_line():
    importers = sorted(m for m, path in MODULES.items() if not _within(m, "tests") and m != "cli"
                       and "cli" in {name.split(".")[0] for name in _imports(path)})
    assert not importers, f"{importers} import cli.py, the roof"


def _package(module: str) -> str:
    path = MODULES[module]
    return module if path.name == "__init__.py" else module.rpartition(".")[0] or module


def test_no_two_subpackages_import_each_other():
    graph: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        if _within(module, "tests") or module == "cli":
            continue
        for name in _imports(path):
            if name in MODULES and MODULES[name].name != "__init__.py" and _package(name) != _package(module):
                graph.setdefault(_package(module), set()).add(_package(name))

    def cycle_from(start: str, node: str, seen: tuple[str, ...]) -> tuple[str, ...] | None:
        for following in sorted(graph.get(node, ())):
            if following == start:
                return seen + (start,)
            if following not in seen:
                found = cycle_from(start, following, seen + (following,))
                if found:
                    return found
        return None

    for package in sorted(graph):
        cycle = cycle_from(package, package, (package,))
        assert cycle is None, f"package cycle: {' -> '.join(cycle)}"
