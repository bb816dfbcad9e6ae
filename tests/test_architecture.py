"""The package layout shows the data flow: no import cycles, lower stages never import higher ones.

Stages, lowest first (README "Architecture"; `_quiet` silences PyBullet's C output, for all):
    skeleton   bodies, joints, kinematics and dynamics of a character's skeleton
    muscles    muscle definitions, Hill curves, routing, compiled kernels, activation dynamics
    model      characters: skeleton + muscles (humanoid, MASS import), rig (feet, falls), inspection
    engine     the PyBullet world with the muscles in the loop (MuscleSim)
    motion     clips: BVH, retargeting, presets, trajectories
    control    trajectory layers, coordinators, policies (checkpoint I/O), training
    sim        one episode: the loop, its records (EpisodeConfig/Result)
    experiments  configs, plans, the tolerance rule, executors, results directories, sweeps, thesis
    ...        everything above (report, bench, CLI) may import any of these

Imports are read with `ast` (lazy imports inside functions count: they are dependencies too).
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "deficit"
LOWER_STAGES = ("_quiet", "skeleton", "muscles", "model", "engine", "motion", "control", "sim", "experiments")


def _modules() -> dict[str, Path]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = list(f.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = defaultdict(set)
    for mod, f in mods.items():
        base = mod.split(".") if f.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            names = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    prefix = base[: len(base) - node.level + 1]
                    target = ".".join(prefix + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                names.append(target)
                names += [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in mods]
            elif isinstance(node, ast.Import):
                names += [a.name for a in node.names]
            edges[mod].update(n for n in names if n.split(".")[0] == "deficit" and n != mod)
    return edges


def _stage(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def _package_graph() -> dict[str, dict[str, list[tuple[str, str]]]]:
    """stage -> stage it imports -> [(importing module, imported module)]."""
    mods = _modules()
    graph: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for a, targets in _imports(mods).items():
        for b in targets:
            sa, sb = _stage(a), _stage(b)
            if sa and sb and sa != sb:
                graph[sa][sb].append((a, b))
    return graph


def test_the_import_reader_sees_imports():
    # guard against a reader that finds nothing (and so no cycle): known edges must be present
    graph = _package_graph()
    assert "skeleton" in graph["muscles"], dict(graph["muscles"])
    assert "muscles" in graph["model"], dict(graph["model"])
    assert "sim" in graph["experiments"], dict(graph["experiments"])
    assert "experiments" in graph["report"], dict(graph["report"])


def test_no_import_cycles_between_packages():
    graph = _package_graph()
    cycles = []

    def visit(node, path):
        for nxt in graph.get(node, {}):
            if nxt == path[0]:
                cycles.append(path + [nxt])
            elif nxt not in path and len(path) < 8:
                visit(nxt, path + [nxt])

    for start in list(graph):
        visit(start, [start])
    detail = []
    for c in cycles:
        hops = [f"{a}->{b}: {graph[a][b][0][0]} imports {graph[a][b][0][1]}" for a, b in zip(c, c[1:])]
        detail.append(" | ".join(hops))
    assert not cycles, "import cycles between packages:\n" + "\n".join(sorted(set(detail)))


def test_lower_stages_never_import_higher_ones():
    graph = _package_graph()
    rank = {s: i for i, s in enumerate(LOWER_STAGES)}
    bad = []
    for sa, targets in graph.items():
        if sa not in rank:
            continue
        for sb, uses in targets.items():
            if sb not in rank or rank[sb] > rank[sa]:
                bad += [f"{a} imports {b}" for a, b in uses]
    assert not bad, "a lower stage imports a higher one:\n" + "\n".join(sorted(bad))
