"""The package's layers point down: no module of ggsd imports a module of a higher layer.

Every ``import`` of every module under ``python/ggsd`` is read with ``ast``, at any depth (lazy
imports inside functions included: a cycle hidden by a lazy import is still a cycle). The
layers follow the pipeline of DESIGN.md, lowest first:

core (geometry, errors, io, config) ← fusion ← data (readers, label sets, text encoders) ←
datasets (prepare, synthetic) ← nn / losses ← loader (transforms, batches, DataLoader) ← train ←
eval / predict ← cli / demo

A module may import its own layer and any lower one. ``ggsd.errors`` imports nothing compiled
(it is what a failed import of the extension would have to report with).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "ggsd"

#: Layer names, lowest first; a module's layer is the entry of its longest listed prefix.
LAYERS = ("core", "fusion", "data", "datasets", "model", "loader", "train", "eval", "app")
LAYER_OF = {
    # core: the compiled geometry, its wrappers, and what everything else needs.
    "ggsd": "core",  # the package itself (``from ggsd import __version__``)
    "ggsd._geom": "core",
    "ggsd._types": "core",
    "ggsd._validate": "core",
    "ggsd.errors": "core",
    "ggsd.allocator": "core",
    "ggsd.io": "core",
    "ggsd.config": "core",
    "ggsd.geom": "core",
    # fusion: 2D features → points (FusedFeatures, Frame are its records; readers build on them).
    "ggsd.fusion": "fusion",
    # data: dataset readers and layout, label sets, the Scene record, text encoders of labels.
    "ggsd.data": "data",
    "ggsd.text": "data",
    # datasets: building a dataset on disk from scans or from generated scenes.
    "ggsd.prepare": "datasets",
    "ggsd.synthetic": "datasets",
    # model
    "ggsd.nn": "model",
    "ggsd.losses": "model",
    # loader: the dataset stage (augmentations, the seeded dataset, collate into the model's
    # SparseTensor input, the DataLoader and its transports): above nn, below what trains on it.
    "ggsd.loader": "loader",
    # train: EMA, checkpoints, DDP, the loop, and the builders that wire a config.
    "ggsd.builders": "train",
    "ggsd.train": "train",
    # eval / predict: metrics, evaluation, inference and its pictures.
    "ggsd.eval": "eval",
    "ggsd.predict": "eval",
    "ggsd.render": "eval",
    # app
    "ggsd.cli": "app",
    "ggsd.demo": "app",
    "ggsd.__main__": "app",
}

#: (importer, imported) pairs that still point up, each with why it is not fixed yet. Keep this
#: short: fix a violation rather than add it here.
KNOWN_EXCEPTIONS: dict[tuple[str, str], str] = {}

#: Modules that must not import the compiled extension, and the extension's name.
NO_COMPILED = ("ggsd.errors",)
COMPILED = "ggsd._geom"
#: (importer, "ggsd._geom") pairs that still exist, with why.
KNOWN_COMPILED: dict[tuple[str, str], str] = {}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _resolve(name: str, known: set[str]) -> str:
    """The longest prefix of ``name`` that is a module (``ggsd.geom.voxelize`` → ``ggsd.geom``)."""
    while name not in known and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def imports_of(source: str, known: set[str]) -> list[tuple[int, str]]:
    """(line, imported ggsd module) of every import in ``source``, at any depth.

    ``from ggsd.x import y`` names the module ``ggsd.x.y`` when that is a module, else
    ``ggsd.x``. A relative import (STYLE.md forbids them) is returned as its dotted text
    (``".x"``), which :func:`violations` reports.
    """
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, _resolve(a.name, known)) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:
            out.append((node.lineno, "." * node.level + (node.module or "")))
        elif isinstance(node, ast.ImportFrom):
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                out.append((node.lineno, full if full in known else _resolve(node.module, known)))
    return sorted({(line, name) for line, name in out if name.split(".")[0] in ("ggsd", "")})


def layer_of(module: str) -> str:
    name = module
    while name not in LAYER_OF:
        if "." not in name:
            raise KeyError(f"{module} has no layer: add it to LAYER_OF in tests/test_layers.py")
        name = name.rsplit(".", 1)[0]
    return LAYER_OF[name]


def violations(modules: dict[str, str]) -> list[str]:
    """``importer:line → imported (layer → higher layer)`` for every import that points up.

    Args:
        modules: module name → its source.
    """
    known = set(modules) | {COMPILED}
    found = []
    for module, source in sorted(modules.items()):
        rank = LAYERS.index(layer_of(module))
        for line, imported in imports_of(source, known):
            if imported.startswith("."):
                found.append(f"{module}:{line} has a relative import {imported!r}")
                continue
            target = LAYERS.index(layer_of(imported))
            if target > rank and (module, imported) not in KNOWN_EXCEPTIONS:
                found.append(
                    f"{module}:{line} imports {imported} ({LAYERS[rank]} → {LAYERS[target]})"
                )
            if (
                module in NO_COMPILED
                and imported == COMPILED
                and (module, imported) not in KNOWN_COMPILED
            ):
                found.append(f"{module}:{line} imports the compiled {COMPILED}")
    return found


@pytest.fixture(scope="module")
def sources() -> dict[str, str]:
    return {name: path.read_text(encoding="utf-8") for name, path in all_modules().items()}


def test_every_module_has_a_layer(sources: dict[str, str]) -> None:
    for module in sources:
        assert layer_of(module) in LAYERS


def test_no_module_imports_a_higher_layer(sources: dict[str, str]) -> None:
    found = violations(sources)
    assert not found, "imports that point up a layer:\n" + "\n".join(found)


def test_known_exceptions_still_exist(sources: dict[str, str]) -> None:
    """An exception that was fixed must leave the list (it would hide a regression)."""
    known = set(sources) | {COMPILED}
    present = {(m, i) for m, s in sources.items() for _, i in imports_of(s, known)}
    stale = [pair for pair in {**KNOWN_EXCEPTIONS, **KNOWN_COMPILED} if pair not in present]
    assert not stale, f"fixed, remove from the known exceptions: {stale}"


def test_the_checker_finds_lazy_and_from_imports() -> None:
    modules = {
        "ggsd.data.scene": "def f():\n    if True:\n        from ggsd.train import engine\n",
        "ggsd.train": "",
        "ggsd.train.engine": "",
        "ggsd.nn": "import ggsd.demo\nfrom ggsd import predict\n",
        "ggsd.demo": "",
        "ggsd.predict": "",
        "ggsd.errors": "def g():\n    from ggsd import _geom\n",
        "ggsd.eval.metrics": "from ggsd.train.engine import train\nfrom ggsd import geom\n",
        "ggsd.geom": "",
        "ggsd.losses": "from .nn import conv\n",
    }
    found = violations(modules)
    assert any(f.startswith("ggsd.data.scene:3 imports ggsd.train.engine") for f in found)
    assert any(f.startswith("ggsd.nn:1 imports ggsd.demo (model → app)") for f in found)
    assert any(f.startswith("ggsd.nn:2 imports ggsd.predict") for f in found)
    assert not any(f.startswith("ggsd.eval.metrics") for f in found)  # down: allowed
    assert "ggsd.losses:1 has a relative import '.nn'" in found
    assert any(f.startswith("ggsd.errors:2 imports the compiled ggsd._geom") for f in found), found
