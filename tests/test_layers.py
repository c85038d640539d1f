"""The library's layers (docs/architecture.md): four wings in order -- core below train and
results, which do not import each other, below grids, below the command line -- and no module
that imports, directly or through others, a module that imports it; at the top of a file or
inside a function."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tdterm", "tdterm_cli")
# A wing may import its own modules and those of the wings it stands on; tdterm's face
# (tdterm/__init__.py: the version) is below all of them.
WINGS = {
    "tdterm.core": set(),
    "tdterm.train": {"tdterm.core"},
    "tdterm.results": {"tdterm.core"},
    "tdterm.grids": {"tdterm.core", "tdterm.train", "tdterm.results"},
    "tdterm_cli": {"tdterm.core", "tdterm.train", "tdterm.results", "tdterm.grids"},
}


def _modules(root: Path = ROOT) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (root / package).rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _wing(module: str) -> str | None:
    return next((w for w in WINGS if module == w or module.startswith(w + ".")), None)


def wrong_way_imports(root: Path = ROOT) -> list[str]:
    """Every import of a module from a wing its importer does not stand on, as 'a -> b'; a
    module of tdterm outside the wings (other than its face) is one too."""
    modules = _modules(root)
    out = []
    for name, path in sorted(modules.items()):
        wing = _wing(name)
        if wing is None:
            if name != "tdterm":
                out.append(f"{name}: outside the wings")
            continue
        for target in sorted(_imports(name, path, modules)):
            other = _wing(target)
            if target != "tdterm" and other != wing and other not in WINGS[wing]:
                out.append(f"{name} -> {target}")
    return out


def _imports(name: str, path: Path, modules: dict) -> set[str]:
    """The project modules ``name`` imports (a package's __init__ counts for its submodules'
    imports of ``from package import x`` only where x is not a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                if f"{target}.{alias.name}" in modules:
                    out.add(f"{target}.{alias.name}")
                elif target in modules:
                    out.add(target)
    out.discard(name)
    return out


def _cycle(graph: dict[str, set[str]]):
    """One circle of the graph, or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_library_and_the_cli_import_in_layers_without_a_circle():
    modules = _modules()
    # A package's __init__ re-exports its submodules: an edge into it is an edge into them, not
    # a circle with them (store/__init__ <- store.queue is how a package is built).
    graph = {name: {t for t in _imports(name, path, modules) if not name.startswith(t + ".")}
             for name, path in modules.items()}  # fmt: skip
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_circle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_the_wings_import_in_order():
    assert wrong_way_imports() == []


def test_a_wrong_way_import_is_found(tmp_path):
    """A copy of the package with one deliberate wrong-way import in each forbidden direction."""
    import shutil

    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    assert wrong_way_imports(tmp_path) == []
    bad = {
        "tdterm/core/runs.py": "from tdterm.train import training",
        "tdterm/train/policy.py": "from tdterm.results.store import models",
        "tdterm/results/report.py": "import tdterm.train.tasks",
        "tdterm/results/claims.py": "from tdterm.grids.grid import GridSpec",
        "tdterm/grids/verify.py": "from tdterm_cli import common",
    }
    for file, line in bad.items():
        path = tmp_path / file
        path.write_text(path.read_text() + "\n\ndef _wrong():\n    " + line + "\n")
    (tmp_path / "tdterm" / "loose.py").write_text("")
    found = wrong_way_imports(tmp_path)
    assert found == [
        "tdterm.core.runs -> tdterm.train.training",
        "tdterm.grids.verify -> tdterm_cli.common",
        "tdterm.loose: outside the wings",
        "tdterm.results.claims -> tdterm.grids.grid",
        "tdterm.results.report -> tdterm.train.tasks",
        "tdterm.train.policy -> tdterm.results.store.models",
    ], found


def test_the_core_wing_imports_no_heavy_library():
    """Run identity, handlers and tasks as data load without torch, a simulator or a database."""
    core = sorted(n for n in _modules() if n.startswith("tdterm.core."))
    code = (
        "import sys\n"
        + "".join(f"import {n}\n" for n in core)
        + (
            "heavy = [m for m in ('torch', 'mujoco', 'pybullet', 'dm_control', 'gymnasium', 'sqlalchemy', 'numpy')"
            " if m in sys.modules]\nprint(','.join(heavy))"
        )
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", out.stdout
