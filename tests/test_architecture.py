"""The package layout's rules: imports only go down the layers, and no module imports itself
back through others (no cycles), counting imports inside functions too.

Layers, bottom up (a package may import its own modules and those of the layers it names):

    fabslam.core        errors, SE(3), camera models, pose files, atomic output
    sequences           dataset readers and the synthetic town
    appearance          bag of words, Chow-Liu, FAB-MAP           (core only)
    vo_frontend         VO, keyframes, verification               (core, sequences)
    backend.evaluation  trajectory metrics and figures            (core)
    backend.graph       pose graphs, g2o, gtsam, optimisation     (core, evaluation)
    backend.gps         GPS readers, alignment, fusion            (core, evaluation, graph)
    backend.maps        the map format on disk                    (everything below but gps)
    backend.dense       TSDF fusion, score volumes, PLY files     (core)
    backend.refine      offline refinement with pycolmap          (core)
    fabslam.app         one sequence, many sessions, export, demo (everything below)
    fabslam.cli         the command line                          (everything)

pycolmap is imported only in backend.refine (`test_pycolmap_only_in_backend_refine`).

A module over 550 lines (packages, benchmarks, tests) says in its docstring, on a line starting
with "Cohesion", why it is one piece (one algorithm, one record, one file format); otherwise it
is split by job (`test_long_modules_say_why_they_are_one_piece`).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fabslam", "sequences", "vo_frontend", "appearance", "backend")

# Layer -> the layers (by module prefix) it may import.
ALLOWED: dict[str, tuple[str, ...]] = {
    "fabslam.core": ("fabslam.core",),
    "sequences": ("fabslam.core", "sequences"),
    "appearance": ("fabslam.core", "appearance"),
    "vo_frontend": ("fabslam.core", "sequences", "vo_frontend"),
    "backend.evaluation": ("fabslam.core", "backend.evaluation"),
    "backend.graph": ("fabslam.core", "backend.evaluation", "backend.graph"),
    "backend.gps": ("fabslam.core", "backend.evaluation", "backend.graph", "backend.gps"),
    "backend.maps": ("fabslam.core", "sequences", "vo_frontend", "appearance",
                     "backend.evaluation", "backend.graph", "backend.maps"),
    "backend.dense": ("fabslam.core", "backend.dense"),
    "backend.refine": ("fabslam.core", "backend.refine"),
    "backend": ("backend",),  # the package's own __init__
    "fabslam.app": ("fabslam.core", "sequences", "vo_frontend", "appearance", "backend",
                    "fabslam.app"),
    "fabslam.cli": PACKAGES,
    "fabslam": ("fabslam.core", "fabslam.cli"),  # fabslam/__init__ and __main__
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> str:
    """The most specific layer prefix of a module name."""
    best = max((k for k in ALLOWED if module == k or module.startswith(k + ".")), key=len)
    return best


def _imports(path: Path) -> set[str]:
    """Project modules imported anywhere in the file (module level or inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        found.update(n for n in names if n.split(".")[0] in PACKAGES)
    return found


def _project_modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            mods[_module_name(path)] = path
    return mods


MODULES = _project_modules()


def _resolve(name: str) -> str | None:
    """The project module an imported name refers to (a module, or a name inside one)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_down_the_layers(module: str) -> None:
    allowed = ALLOWED[_layer(module)]
    bad = sorted(
        target for name in _imports(MODULES[module])
        if (target := _resolve(name)) is not None
        and not any(target == a or target.startswith(a + ".") for a in allowed)
    )
    assert bad == [], f"{module} (layer {_layer(module)}) imports {bad}"


def test_no_import_cycles() -> None:
    edges = {m: {t for n in _imports(p) if (t := _resolve(n)) and t != m}
             for m, p in MODULES.items()}
    # A package's __init__ importing its submodules is not a cycle of the code's logic.
    for m in edges:
        edges[m] = {t for t in edges[m] if not m.startswith(t + ".")}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    assert cycles == []


def test_every_module_belongs_to_a_layer() -> None:
    assert all(_layer(m) for m in MODULES)


def test_pycolmap_only_in_backend_refine() -> None:
    """pycolmap types stay inside backend/refine (numpy at its boundary)."""
    users = []
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n.split(".")[0] == "pycolmap" for n in names):
                    users.append(_module_name(path))
    assert users and all(u.startswith("backend.refine") for u in users), users


# A module this long holds several jobs unless its docstring says why it is one piece.
MAX_LINES = 550
COHESION_MARKER = "Cohesion"


def _long_modules_without_cohesion_note(root: Path, max_lines: int = MAX_LINES) -> list[str]:
    """Python files under `root` (project packages, benchmarks, tests) over `max_lines`
    lines whose module docstring has no line starting with "Cohesion"."""
    bad = []
    for folder in (*PACKAGES, "benchmarks", "tests"):
        for path in sorted((root / folder).rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            if text.count("\n") <= max_lines:
                continue
            doc = ast.get_docstring(ast.parse(text, filename=str(path))) or ""
            if not any(line.startswith(COHESION_MARKER) for line in doc.splitlines()):
                bad.append(path.relative_to(root).as_posix())
    return bad


def test_long_modules_say_why_they_are_one_piece() -> None:
    bad = _long_modules_without_cohesion_note(ROOT)
    assert bad == [], f"over {MAX_LINES} lines without a 'Cohesion' note in the docstring: {bad}"


def test_cohesion_check_finds_a_long_module(tmp_path: Path) -> None:
    (tmp_path / "fabslam").mkdir()
    body = "x = 1\n" * 20
    (tmp_path / "fabslam" / "long.py").write_text('"""Several jobs."""\n' + body)
    (tmp_path / "fabslam" / "noted.py").write_text(
        '"""One job.\n\nCohesion (over 500 lines, one algorithm): why.\n"""\n' + body)
    (tmp_path / "fabslam" / "short.py").write_text('"""Short."""\nx = 1\n')
    assert _long_modules_without_cohesion_note(tmp_path, max_lines=10) == ["fabslam/long.py"]
