"""Imports run one way (docs/ARCHITECTURE.md, "Layers"): core ← I/O ← models ← pipeline ← services and CLI, with the
studio, training and evaluation beside the pipeline. Every import statement counts, at the top of a file or inside a
function; parsed with ``ast``, nothing is imported."""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("egoavatar", "services", "clients", "benchmarks")

CORE, IO, MODELS, BESIDE, TOP = range(5)
# module (or package) -> layer; the longest matching prefix decides
LAYERS = {
    "egoavatar": CORE,  # the package's __init__
    "egoavatar.errors": CORE,
    "egoavatar.paths": CORE,
    "egoavatar.cameras": CORE,
    "egoavatar.views": CORE,
    "egoavatar.headset": CORE,
    "egoavatar.subjects": CORE,
    "egoavatar.lru": CORE,
    "egoavatar.character": CORE,
    "egoavatar.v1": CORE,
    "egoavatar.character.export": IO,
    "egoavatar.video": IO,
    "egoavatar.head_pose": IO,
    "egoavatar.bvh": IO,
    "egoavatar.bundle": IO,
    "egoavatar.dataset": IO,
    "egoavatar.onnx_model": IO,
    "egoavatar.splatting.ply": IO,
    "egoavatar.pose_detector": MODELS,
    "egoavatar.motion_prior": MODELS,
    "egoavatar.ik_solver": MODELS,
    "egoavatar.ik_kinematics": MODELS,
    "egoavatar.motion_deformer": MODELS,
    "egoavatar.silhouette": MODELS,
    "egoavatar.ego_deformer": MODELS,
    "egoavatar.splatting": MODELS,
    "egoavatar.gaussian_predictor": MODELS,
    "egoavatar.texel_kernels": MODELS,
    "egoavatar.perceptual": MODELS,
    "egoavatar.pipeline": BESIDE,
    "egoavatar.studio": BESIDE,
    "egoavatar.training": BESIDE,
    "egoavatar.evaluation": BESIDE,
    "egoavatar.evaluation.metrics": CORE,  # pure functions (the studio picks its test motions with one)
    "egoavatar.cli": TOP,
    "services": TOP,
    "clients": TOP,
    "benchmarks": TOP,
}
# side by side in one layer, what may not import what: the pipeline serves without the studio, training or
# evaluation; the studio (the dataset generator) comes before training and evaluation; services are the serving path
APART = {
    "egoavatar.pipeline": ("egoavatar.studio", "egoavatar.training", "egoavatar.evaluation"),
    "egoavatar.studio": ("egoavatar.pipeline", "egoavatar.training", "egoavatar.evaluation"),
    "egoavatar.training": ("egoavatar.pipeline",),
    "egoavatar.evaluation": ("egoavatar.pipeline",),
    "services": ("egoavatar.cli", "egoavatar.studio", "egoavatar.training", "egoavatar.evaluation", "benchmarks"),
    "clients": ("egoavatar.cli", "egoavatar.studio", "egoavatar.training", "egoavatar.evaluation", "egoavatar.pipeline",
                "services", "benchmarks"),
    "egoavatar.cli": ("services", "benchmarks"),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    return ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)


def _sources() -> dict[str, Path]:
    files = [f for r in SOURCES for f in sorted((ROOT / r).rglob("*.py"))]
    return {_module_name(f): f for f in files if "_pb2" not in f.name and "__pycache__" not in f.parts}


@functools.cache
def _modules() -> frozenset[str]:
    return frozenset(_sources())


def _imports(name: str, path: Path, text: str | None = None) -> list[tuple[str, int, bool]]:
    """(imported module, line, at the top of the file) for every import of our packages in ``path`` (or in
    ``text``, read as that file)."""
    tree = ast.parse(path.read_text() if text is None else text, str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, top) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative: resolve against the package
                    parts = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*parts, base] if base else parts)
                names = [f"{base}.{a.name}" for a in child.names]
                if not all(n in _modules() for n in names):  # `from pkg import module` does not use pkg's names
                    out.append((base, child.lineno, top))
                out.extend((n, child.lineno, top) for n in names)
            elif not isinstance(child, ast.If | ast.Try | ast.With) or not top:
                visit(child, False)
            else:
                visit(child, top)  # a guard at module level stays at the top

    visit(tree, True)
    return [(m, line, top) for m, line, top in out if m.split(".")[0] in {*SOURCES, "tests"}]


def _prefix(name: str, table) -> str | None:
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in table:
            return ".".join(parts[:i])
    return None


def violations(sources: dict[str, Path], texts: dict[str, str] | None = None) -> list[str]:
    """One line per import against the layers; ``texts``: modules' sources to read instead of their files."""
    texts = texts or {}
    bad = []
    for name, path in sources.items():
        own = _prefix(name, LAYERS)
        assert own is not None, f"{name} has no layer: add it to LAYERS in tests/test_layering.py"
        for target, line, _ in _imports(name, path, texts.get(name)):
            if target.split(".")[0] == "tests":
                bad.append(f"{path.relative_to(ROOT)}:{line} imports test support ({target})")
                continue
            if target not in sources and target.rpartition(".")[0] not in sources:
                continue  # a name imported from a module, already checked as that module
            other = _prefix(target, LAYERS)
            if other is None or target == name:
                continue
            if LAYERS[other] > LAYERS[own]:
                bad.append(f"{path.relative_to(ROOT)}:{line} ({own}, layer {LAYERS[own]}) imports {target} "
                           f"({other}, layer {LAYERS[other]})")
            apart = _prefix(name, APART)
            if apart and LAYERS[other] >= BESIDE and any(target == t or target.startswith(t + ".") for t in APART[apart]):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({apart}) imports {target}, which it must not")
    return bad


def cycles(sources: dict[str, Path]) -> list[list[str]]:
    """Strongly connected components (of more than one module) of the top-of-file import graph."""
    graph = {n: sorted({t if t in sources else t.rpartition(".")[0] for t, _, top in _imports(n, p) if top}
                       & (sources.keys() - {n})) for n, p in sources.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            strongconnect(v)
    return out


def test_no_lower_layer_imports_a_higher_one():
    bad = violations(_sources())
    assert not bad, "imports against the layers (docs/ARCHITECTURE.md):\n" + "\n".join(bad)


def test_no_import_cycles():
    found = cycles(_sources())
    assert not found, f"import cycles among top-of-file imports: {found}"


TESTS_ON_PATH: set[str] = set()  # the gateway benchmarks start their stacks with egoavatar.pipeline.topology


def test_no_source_puts_the_tests_on_its_path():
    found = [str(p.relative_to(ROOT)) for p in _sources().values()
             if re.search(r"sys\.path\.(insert|append)\(.*tests", p.read_text())]
    assert sorted(set(found) - TESTS_ON_PATH) == [], "test support belongs under tests/; import it from there only in tests"


@pytest.mark.parametrize("source, target", [("egoavatar.ik_solver", "egoavatar.cli.ik"),
                                            ("egoavatar.pipeline.stages", "egoavatar.studio.rig"),
                                            ("egoavatar.character.model", "egoavatar.bundle")])
def test_a_back_import_is_caught(source, target):
    sources = _sources()
    text = sources[source].read_text() + f"\n\ndef _f():\n    import {target}  # noqa: F401\n"
    bad = violations(sources, {source: text})
    assert any(target in b for b in bad), bad
