"""One-way imports between the packages, and no import cycles (imports inside functions count too).

The rule (docs/architecture.md):

- ``kbr.curate`` imports nothing of ours;
- ``kbr.train`` imports only ``kbr.curate.index`` of ours;
- ``kbr.eval`` imports ``kbr.train`` and ``kbr.curate.index``;
- any of them may import the top-level ``kbr`` itself (its ``__version__``, for the records), which imports nothing;
- a CLI module (``<pkg>.cli``, ``<pkg>.__main__``, ``kbr.cli``) imports libraries, never the reverse;
- nothing of ours (the packages, ``tests/``, ``bench/``) imports a top-level ``curate``, ``train`` or ``eval``: the
  folders install as ``kbr.curate``, ``kbr.train`` and ``kbr.eval`` (pyproject.toml), and a bare ``import train``
  only works by accident from the repository root, where it would also pick up a user's own ``train.py``.

No Python file of ours is over ``MAX_LINES`` lines (the house rule, docs/architecture.md): a file that grows past
it is split by job.

The graph is read from the source with `ast`, so an import behind ``if TYPE_CHECKING:`` or inside a function
is an edge like any other: a lazy import still makes a cycle, it only hides it until run time.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("curate", "train", "eval")  # folders at the root, installed as kbr.<folder>
MAX_LINES = 400
LINE_LIMITED = (*PACKAGES, "kbr", "tests", "bench")  # folders whose .py files the line limit covers
ALLOWED = {  # package -> packages (or single modules) of ours its library modules may import
    "kbr": set(),
    "kbr.curate": {"kbr.curate"},
    "kbr.train": {"kbr.train", "kbr.curate.index"},
    "kbr.eval": {"kbr.eval", "kbr.train", "kbr.curate.index"},
}


def module_name(root: Path, path: Path) -> str:
    """``curate/shots/detect.py`` -> ``kbr.curate.shots.detect`` (installed name); ``pkg/__init__.py`` -> ``pkg``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    if parts[0] in PACKAGES:
        parts.insert(0, "kbr")
    return ".".join(parts)


def collect_modules(root: Path) -> dict[str, Path]:
    """Every module of ours under `root`: the three packages and the ``kbr`` package (the entry point)."""
    return {module_name(root, p): p for pkg in (*PACKAGES, "kbr") for p in sorted((root / pkg).rglob("*.py"))}


def bare_imports(path: Path) -> list[tuple[str, int]]:
    """``(name, line)`` for every absolute import of a top-level ``curate``, ``train`` or ``eval`` in `path`."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and not node.level and node.module else [])
        out += [(n, node.lineno) for n in names if n.split(".")[0] in PACKAGES]
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of dotted `name` that is one of our modules (None: not ours)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def imports_of(mod: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """``(imported module, line)`` for every import of ours in `path`, wherever it sits in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = mod.split(".") if is_pkg else mod.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import sub` imports the module pkg.sub when there is one, else a name of pkg
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        for name in names:
            target = _resolve(name, modules)
            if target is not None and target != mod:
                out.append((target, node.lineno))
    return out


def is_cli(mod: str) -> bool:
    """CLI modules: ``kbr.cli``, ``kbr.__main__``, ``<pkg>.cli`` and ``<pkg>.__main__``."""
    return mod.split(".")[-1] in ("cli", "__main__")


def package_of(mod: str) -> str:
    """``kbr.curate.shots.detect`` -> ``kbr.curate``; ``kbr.cli`` and ``kbr`` -> ``kbr``."""
    parts = mod.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 and parts[1] in PACKAGES else "kbr"


def _allowed(src: str, dst: str) -> bool:
    if src in ("kbr.cli", "kbr.__main__"):
        return is_cli(dst)
    pkg = package_of(src)
    if is_cli(dst):  # only a package's own entry points may import its CLI
        return is_cli(src) and package_of(dst) == pkg
    if dst == "kbr":  # the top-level package alone (its __version__), never kbr.cli through it
        return True
    return any(dst == a or dst.startswith(a + ".") for a in ALLOWED[pkg])


def violations(root: Path) -> list[str]:
    """Wrong-way imports, one line each: ``file:line: src imports dst``; and every bare top-level import."""
    modules = collect_modules(root)
    out = []
    for mod, path in modules.items():
        for dst, line in imports_of(mod, path, modules):
            if not _allowed(mod, dst):
                out.append(f"{path.relative_to(root)}:{line}: {mod} imports {dst}")
    scripts = [p for d in ("tests", "bench") for p in sorted((root / d).rglob("*.py"))]
    for path in [*modules.values(), *scripts]:
        for name, line in bare_imports(path):
            out.append(f"{path.relative_to(root)}:{line}: imports top-level {name} (installed as kbr.{name})")
    return out


def cycles(root: Path) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan), each sorted."""
    modules = collect_modules(root)
    graph = {m: sorted({d for d, _ in imports_of(m, p, modules)}) for m, p in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def long_files(root: Path, limit: int = MAX_LINES) -> list[str]:
    """``path: N lines`` for every Python file of ours over ``limit`` lines."""
    paths = [p for d in LINE_LIMITED for p in sorted((root / d).rglob("*.py"))]
    out = []
    for p in paths:
        if p.is_file() and (n := len(p.read_text().splitlines())) > limit:
            out.append(f"{p.relative_to(root)}: {n} lines")
    return out


def test_no_file_over_the_line_limit():
    bad = long_files(REPO)
    assert not bad, f"files over {MAX_LINES} lines (split them by job):\n" + "\n".join(bad)


def test_the_line_limit_catches_a_long_file(tmp_path):
    root = _tree(tmp_path, {"train/long.py": "x = 1\n" * (MAX_LINES + 1), "eval/short.py": "x = 1\n" * MAX_LINES})
    assert long_files(root) == [f"train/long.py: {MAX_LINES + 1} lines"]


def test_imports_go_one_way():
    bad = violations(REPO)
    assert not bad, "wrong-way imports:\n" + "\n".join(bad)


def test_no_import_cycles():
    found = cycles(REPO)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_every_package_is_seen():
    modules = collect_modules(REPO)
    for name in ("kbr.curate.index", "kbr.curate.pipeline", "kbr.train.trainer", "kbr.eval.score", "kbr.cli"):
        assert name in modules
    edges = {d for m, p in modules.items() for d, _ in imports_of(m, p, modules)}
    assert "kbr.curate.index" in edges and "kbr.train.export" in edges  # train and eval do use what they may


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name in ("kbr/__init__.py", "curate/__init__.py", "train/__init__.py", "eval/__init__.py", *files):
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(files.get(name, ""))
    return tmp_path


@pytest.mark.parametrize("files, expected", [
    ({"train/export.py": "def f():\n    from kbr.eval.predict import register\n", "eval/predict.py": ""},
     "train/export.py:2: kbr.train.export imports kbr.eval.predict"),
    ({"curate/frames.py": "import kbr.train.data\n", "train/data.py": ""},
     "kbr.curate.frames imports kbr.train.data"),
    ({"train/data.py": "from kbr.curate.pipeline import run\n", "curate/pipeline.py": ""},
     "kbr.train.data imports kbr.curate.pipeline"),
    ({"eval/demo.py": "from kbr.eval.cli import run_predict\n", "eval/cli.py": ""},
     "kbr.eval.demo imports kbr.eval.cli"),
    ({"curate/executor.py": "from . import cli\n", "curate/cli.py": ""}, "kbr.curate.executor imports kbr.curate.cli"),
    ({"eval/score.py": "from train.export import load_depth_net\n", "train/export.py": ""},
     "eval/score.py:1: imports top-level train.export (installed as kbr.train.export)"),
    ({"tests/test_x.py": "import curate.index as index\n"}, "tests/test_x.py:1: imports top-level curate.index"),
    ({"train/provenance.py": "from kbr import cli\n", "kbr/cli.py": ""}, "kbr.train.provenance imports kbr.cli"),
])
def test_the_checker_catches_a_wrong_way_import(tmp_path, files, expected):
    bad = violations(_tree(tmp_path, files))
    assert any(expected in line for line in bad), bad


def test_the_top_level_package_itself_may_be_imported(tmp_path):
    """``import kbr`` (the version, for a run's record) is no wrong-way import; ``kbr.cli`` through it is."""
    assert violations(_tree(tmp_path, {"train/provenance.py": "def f():\n    import kbr\n"})) == []


def test_the_checker_catches_a_lazy_cycle(tmp_path):
    root = _tree(tmp_path, {
        "curate/intrinsics/__init__.py": "",
        "curate/intrinsics/plan.py": "from kbr.curate.intrinsics.camera import NAMES\n",
        "curate/intrinsics/camera.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                       "    from kbr.curate.intrinsics.plan import Params\n",
        "curate/index.py": "",
        "train/data.py": "from kbr.curate.index import FRAMES\n",
        "eval/predict.py": "def load():\n    from kbr.train.data import x\n",
    })
    assert cycles(root) == [["kbr.curate.intrinsics.camera", "kbr.curate.intrinsics.plan"]]
    assert violations(root) == []
