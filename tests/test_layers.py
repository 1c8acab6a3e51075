"""The floors of the house (README, "Architecture"): the import-linter contracts of pyproject.toml
hold, a forbidden import breaks them, and no two modules import each other even indirectly."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "orchestration", "robot_agent", "base_station", "target_sim")
LINT = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
        "sys.exit(lint_imports_command())", "--no-cache", "--no-logo"]


def lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(LINT, cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_import_contracts_hold():
    res = lint(ROOT)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "6 kept, 0 broken" in res.stdout


@pytest.fixture(scope="module")
def house(tmp_path_factory) -> Path:
    """A copy of the packages and pyproject.toml, to break."""
    dst = tmp_path_factory.mktemp("house")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


@pytest.mark.parametrize("module, line, contract", [
    ("robot_agent/node.py", "import base_station.strategies", "Robots and the target never import the base station"),
    ("target_sim/node.py", "import cvxpy", "Robots and the target never import the base station"),
    ("common/maths/kalman.py", "import zenoh", "The maths imports no Zenoh"),
    ("common/maths/graphs.py", "import sqlite3", "The maths imports no Zenoh"),
    ("common/wire/codec.py", "from orchestration import rundb", "Floors: orchestration"),
    ("base_station/node.py", "import robot_agent.node", "Floors: orchestration"),
    ("common/maths/kalman.py", "from common.wire import messages", "common's floors"),
    ("common/maths/kalman.py", "from common.maths import fusion", "No import circles"),
    ("robot_agent/rounds.py", "import zenoh", "Node logic, the wire and the scenario never touch Zenoh"),
    ("common/wire/messages.py", "from common.transport import shell", "Node logic, the wire and the scenario"),
], ids=["robot->base", "target->cvxpy", "maths->zenoh", "maths->sqlite", "wire->orchestration",
        "base->robot", "maths->wire", "circle", "robot->zenoh", "wire->shell"])
def test_a_forbidden_import_breaks_its_contract(house, module, line, contract):
    path = house / module
    before = path.read_text()
    try:
        path.write_text(before + f"\n\ndef _forbidden():\n    {line}  # noqa\n")
        res = lint(house)
    finally:
        path.write_text(before)
    assert res.returncode == 1, res.stdout[-3000:]
    flat = " ".join(res.stdout.split())  # contract names are wrapped over lines
    verdict = re.search(r"\b(KEPT|BROKEN)\b", flat[flat.index(contract):])
    assert verdict and verdict.group(1) == "BROKEN", res.stdout[-3000:]


def _module_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (at any level of the file, lazy imports included)."""
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = p
    mods["run_cluster"] = ROOT / "run_cluster.py"
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for name in names:
                if name in mods and name != m:
                    graph[m].add(name)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return out


def test_the_circle_finder_finds_circles():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_between_any_two_modules():
    graph = _module_graph()
    assert len(graph) > 60
    assert _circles(graph) == []
    assert not [m for m, deps in graph.items() if "run_cluster" in deps], "run_cluster.py is the entry point only"


def _floor(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "common" and len(parts) > 1 else parts[0]


def package_graph() -> str:
    """One line per package: what it imports of the project (README, "Architecture")."""
    deps: dict[str, set[str]] = {}
    for m, imported in _module_graph().items():
        deps.setdefault(_floor(m), set()).update(_floor(x) for x in imported)
    order = ["run_cluster", "orchestration", "base_station", "robot_agent", "target_sim", "common.transport",
             "common.wire", "common.scenario", "common.maths", "common.errors"]
    assert set(deps) <= set(order) | {"common"}, sorted(set(deps) - set(order))
    lines = []
    for pkg in order:
        uses = [d for d in order if d in deps.get(pkg, set()) - {pkg}]
        lines.append(f"{pkg:<17} -> {', '.join(uses) if uses else '-'}")
    return "\n".join(lines)


def test_the_readme_shows_the_package_graph_as_it_is():
    readme = (ROOT / "README.md").read_text()
    expected = package_graph()
    assert expected in readme, "README's package graph is out of date; it is now:\n" + expected


def test_the_readme_tour_names_every_module():
    """Each row of the README's module tour names every module of its package, and nothing in
    backticks that is not a module (or subpackage) of that package."""
    readme = (ROOT / "README.md").read_text()
    tour = readme[readme.index("### Module tour"):]
    tour = tour[:tour.index("\n## ")]
    rows = dict(re.findall(r"^\| `([a-z_/]+/)` \| (.*) \|$", tour, re.M))
    assert {"orchestration/", "base_station/", "robot_agent/", "target_sim/", "common/maths/", "common/wire/",
            "common/scenario/", "common/transport/", "common/"} <= set(rows)
    problems = []
    for folder, text in rows.items():
        if folder == "bench/":
            continue
        root = ROOT / folder
        files = root.rglob("*.py") if folder != "common/" else root.glob("*.py")
        stems = {p.stem for p in files if p.name not in ("__init__.py", "__main__.py")}
        subpackages = {f"{d.name}/" for d in root.iterdir() if (d / "__init__.py").exists()}
        named = set(re.findall(r"`([a-z_]+/?)`", text))
        problems += [f"{folder}: {m} not in the tour" for m in sorted(stems - named)]
        problems += [f"{folder}: `{m}` is not one of its modules" for m in sorted(named - stems - subpackages)
                     if folder != "common/" or m not in subpackages]
    assert not problems, problems


def test_the_code_is_ruff_clean():
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-4000:]
