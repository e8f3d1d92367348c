"""The package's structure: no import cycle, every module names its notebook or role, moved names still resolve."""

from __future__ import annotations

import ast
import importlib
import warnings
from pathlib import Path

import pytest

import selfdeco_lite as sd

PKG = Path(sd.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """``module -> modules of the package it imports``, at any depth of its code (function-level imports too).

    A module's own ancestors (``from . import x`` names the package) are not edges: importing a sub-module
    always runs its package's ``__init__`` first, which is not a cycle in the design."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        pkg = m if path.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                targets = [target] + [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                if t in mods and t != m and not m.startswith(t + "."):
                    graph[m].add(t)
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        stack.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_walker_finds_a_cycle_when_there_is_one():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_in_the_package():
    graph = import_graph()
    assert len(graph) > 25 and graph["selfdeco_lite.evaluate"] >= {"selfdeco_lite.datasets.nyuv2"}
    assert _find_cycle(graph) is None, f"import cycle: {' -> '.join(_find_cycle(graph))}"


def test_io_holds_no_dataset_code():
    """Real datasets' formats live in selfdeco_lite.datasets; io is the package's own sequence folder."""
    graph = import_graph()
    assert not any(m.startswith("selfdeco_lite.datasets") for m in graph["selfdeco_lite.io"])
    text = (PKG / "io.py").read_text()
    assert "def read_kitti" not in text and "h5py" not in text
    assert "def precompute_poses" not in (PKG / "pose.py").read_text()
    assert "class ModelPredictor" not in (PKG / "train.py").read_text()


NOTEBOOKS = {p.stem for p in (PKG.parent / "notebooks").glob("[0-9][0-9]_*.ipynb")}


@pytest.mark.parametrize("name", ["geometry", "synthetic", "keypoints", "pose", "pose_cache", "warp", "losses",
                                  "sparse_conv", "pac", "model", "data", "train", "predict", "metrics", "baselines",
                                  "evaluate"])
def test_concept_modules_name_their_notebook(name):
    if not NOTEBOOKS:
        pytest.skip("no notebooks next to the package (an installed copy)")
    doc = importlib.import_module(f"selfdeco_lite.{name}").__doc__ or ""
    named = {n for n in NOTEBOOKS if n in doc}
    assert "Notebook" in doc and named, f"selfdeco_lite.{name}'s docstring names no notebook of {sorted(NOTEBOOKS)}"


def test_unknown_names_raise_attribute_error():
    """Every name has one home: the package resolves its modules and nothing else."""
    assert sd.io is importlib.import_module("selfdeco_lite.io")
    for obj, name in ((sd, "real_data"), (sd, "download"), (sd, "nonexistent"), (sd.io, "Sequence")):
        with pytest.raises(AttributeError, match=f"no attribute '{name}'"):
            getattr(obj, name)


def test_the_library_uses_no_deprecated_name():
    """Importing every module with DeprecationWarnings as errors: the library uses no deprecated API."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        for name in _modules():
            if name != "selfdeco_lite.__main__":
                importlib.import_module(name)


def test_every_subpackage_is_in_the_distribution():
    """pyproject lists packages explicitly: a sub-package missing there works editable and breaks a wheel."""
    import tomllib

    pyproject = PKG.parent / "pyproject.toml"
    if not pyproject.is_file():
        pytest.skip("an installed copy: no pyproject.toml next to the package")
    listed = set(tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(PKG.parent).parts) for p in PKG.rglob("__init__.py")}
    assert found == listed
