"""The package layout stays a DAG a reader can draw, and a Push-T command never imports robosuite."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _type_checking_only(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def import_graph() -> dict[str, set[str]]:
    """module -> rtidp modules it imports (at module level or inside functions; TYPE_CHECKING blocks excluded)."""
    modules = {".".join(p.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__"): p for p in SRC.rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("rtidp"):
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names if a.name.startswith("rtidp")]
            else:
                continue
            if _type_checking_only(node, parents):
                continue
            for name in names:
                target = name if name in modules else name.rsplit(".", 1)[0]
                if target != mod and target in modules:
                    graph[mod].add(target)
    return graph


def package(mod: str) -> str:
    parts = mod.split(".")
    return ".".join(parts[:2])


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_no_module_import_cycle():
    assert find_cycle(import_graph()) is None


def test_no_package_import_cycle():
    pkg: dict[str, set[str]] = defaultdict(set)
    for mod, targets in import_graph().items():
        for t in targets:
            if package(t) != package(mod) and package(mod) != "rtidp":  # rtidp/__init__ only re-exports lazily
                pkg[package(mod)].add(package(t))
    cycle = find_cycle(pkg)
    assert cycle is None, f"package import cycle: {' -> '.join(cycle)}"
    assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]  # the check itself can fail


def test_push_t_paths_do_not_import_robosuite():
    code = ("import sys; from rtidp.cli import build_parser; build_parser(); import rtidp.evaluate.rollout, "
            "rtidp.data.dataset, rtidp.interop; print('robosuite' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False" and "robosuite" not in out.stderr


def test_no_two_modules_import_each_other():
    """A direct two-way import (lazy ones included) is the smallest cycle; named here so a failure says which pair."""
    graph = import_graph()
    pairs = sorted({tuple(sorted((a, b))) for a, ts in graph.items() for b in ts if a in graph.get(b, set())})
    assert pairs == []


def test_modules_stay_readable():
    long = {str(p.relative_to(SRC)): n for p in SRC.rglob("*.py") if (n := len(p.read_text().splitlines())) > 400}
    assert long == {}


def test_policy_kinds_are_named_only_in_their_registry():
    """No `if method == "sdp"` outside rtidp.kinds (and the SDP / CP samplers' own name constants)."""
    import re

    pattern = re.compile(r'"sdp"|"cp"|== "dp"')
    allowed = {"kinds", "sampling/streaming.py", "sampling/consistency.py"}
    hits = [f"{p.relative_to(SRC)}:{i}" for p in SRC.rglob("*.py") for i, line in enumerate(p.read_text().splitlines(), 1)
            if pattern.search(line) and not any(str(p.relative_to(SRC / "rtidp")).startswith(a) for a in allowed)]
    assert hits == []


def test_samplers_implement_the_protocols():
    from rtidp.config import NoiseConfig
    from rtidp.deploy.compiled import CompiledWarm
    from rtidp.sampling import base
    from rtidp.sampling.consistency import ConsistencySampler
    from rtidp.sampling.full import FullSampler
    from rtidp.sampling.rti import WarmStart
    from rtidp.sampling.streaming import StreamingSampler

    n = NoiseConfig()
    assert isinstance(FullSampler(n), base.Sampler) and isinstance(ConsistencySampler(n, (99,)), base.Sampler)
    assert isinstance(WarmStart(n), base.WarmSampler)
    sdp = StreamingSampler(n, 20, 2, 8)
    assert isinstance(sdp, base.Sampler) and isinstance(sdp, base.WarmSampler)
    assert all(callable(getattr(CompiledWarm, m, None)) for m in ("run",)) and isinstance(CompiledWarm.nfe, property)
