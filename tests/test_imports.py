"""The library's imports run one way, from the notebooks down to the flow: no import circles."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "efis_nb"
MODULES = sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__")


def _imports(module: str, *, top_level_only: bool) -> set[str]:
    """The efis_nb modules ``module`` imports (anywhere in it, or only at module level)."""
    tree = ast.parse((PKG / f"{module}.py").read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and (node.level == 1 or (node.module or "").startswith("efis_nb")):
            base = (node.module or "").removeprefix("efis_nb").lstrip(".")
            out |= {base.split(".")[0]} if base else {a.name for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("efis_nb.")}
    return {m for m in out if m in MODULES and m != module}


def _cycles(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    def reach(a):
        seen, stack = set(), [a]
        while stack:
            for b in graph[stack.pop()]:
                if b not in seen:
                    seen.add(b)
                    stack.append(b)
        return seen
    return sorted({tuple(sorted((a, b))) for a in graph for b in graph[a] if a in reach(b)})


def test_no_import_circles():
    everywhere = {m: _imports(m, top_level_only=False) for m in MODULES}
    # the one exception: efis_nb.implicit re-exports the SIREN names of efis_nb.siren lazily, on first
    # attribute access (a module __getattr__), for code written before siren.py was split off
    assert everywhere["implicit"] == {"siren"}
    everywhere["implicit"] = set()
    assert _cycles(everywhere) == []
    assert _cycles({m: _imports(m, top_level_only=True) for m in MODULES}) == []
    for low, high in (("checkpoint", "train"), ("shapes", "figure"), ("implicit", "siren")):
        assert high not in _imports(low, top_level_only=True) and low in everywhere[high] | {"implicit"}


def test_importing_a_low_module_does_not_import_the_ones_above():
    code = ("import sys, efis_nb.implicit; "
            "assert 'efis_nb.siren' not in sys.modules; "
            "from efis_nb.implicit import SirenSDF; assert SirenSDF.__module__ == 'efis_nb.siren'; "
            "from efis_nb import shapes; assert shapes.get('figure_rest', res=24).name == 'figure_rest'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
