"""The package's imports run one way: between folders from the machinery (runs, viz) down to the flow and
the surfaces, with no import circle between modules and no lazy re-export (module ``__getattr__``)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "efis_nb"

#: The floors of the house, bottom up: a module may import modules of its own folder and of lower floors
#: only. Two folders on one floor do not import each other.
FLOORS = {
    "util": 0,
    "flow": 1, "surfaces": 1,
    "losses": 2,
    "training": 3,
    "morphing": 4,
    "edit": 5,
    "baselines": 6, "viz": 6,
    "runs": 7,
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(module: str, *, top_level_only: bool) -> set[str]:
    """The efis_nb modules ``module`` imports (anywhere in it, or only at module level).

    ``from efis_nb.pkg import mod`` counts as importing ``efis_nb.pkg.mod`` when that is a module (and not
    the folder's ``__init__``); relative imports are refused (the layout is spelled out in full paths).
    """
    tree = ast.parse(MODULES[module].read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{module}: relative import of {node.module!r}"
            base = node.module or ""
            if not base.startswith("efis_nb"):
                continue
            subs = {f"{base}.{a.name}" for a in node.names} & MODULES.keys()
            out |= subs if subs else {base}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("efis_nb")}
    return {m for m in out if m in MODULES and m != module}


def _folder(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in FLOORS) else None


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


def test_every_module_lives_in_a_folder_of_the_layout():
    loose = sorted(m for m in MODULES if _folder(m) is None and m not in ("efis_nb", "efis_nb.__main__"))
    assert loose == [], f"modules outside the folders of FLOORS: {loose}"
    assert {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()} == set(FLOORS)


def test_no_import_circles():
    for top in (True, False):
        graph = {m: _imports(m, top_level_only=top) for m in MODULES}
        # a folder's __init__ that re-exports its modules (efis_nb.losses, efis_nb.edit) is their face:
        # the modules of the folder import each other directly, never through it
        for face in ("efis_nb.losses", "efis_nb.edit"):
            assert not any(face in graph[m] for m in MODULES if m.startswith(face + ".")), face
        assert _cycles(graph) == [], "top level" if top else "anywhere"


def _layering_violations(graph: dict[str, set[str]]) -> list[str]:
    wrong = []
    for m, targets in graph.items():
        a = _folder(m)
        if a is None:                               # efis_nb/__init__.py and __main__.py stand on top
            continue
        for t in sorted(targets):
            b = _folder(t)
            if b is None:
                wrong.append(f"{m} imports the package root")
            elif b != a and FLOORS[b] >= FLOORS[a]:
                wrong.append(f"{m} ({a}, floor {FLOORS[a]}) imports {t} ({b}, floor {FLOORS[b]})")
    return wrong


def test_folders_import_only_lower_floors():
    assert _layering_violations({m: _imports(m, top_level_only=False) for m in MODULES}) == []


def test_the_layering_check_catches_an_upward_and_a_sideways_import():
    up = {"efis_nb.flow.coupling": {"efis_nb.morphing.fields"}}
    side = {"efis_nb.viz.view2d": {"efis_nb.baselines.table2"}}
    down = {"efis_nb.runs.cli": {"efis_nb.viz.view2d", "efis_nb.flow.efis_flow"}}
    assert len(_layering_violations(up)) == 1 and len(_layering_violations(side)) == 1
    assert _layering_violations(down) == []
    assert _cycles({"a": {"b"}, "b": {"a"}}) == [("a", "b")]


def test_no_lazy_re_exports():
    lazy = [m for m, p in MODULES.items()
            if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in ast.parse(p.read_text()).body)]
    assert lazy == []


def test_importing_the_package_leaves_the_machinery_and_heavy_views_out():
    """``import efis_nb`` loads the mathematics (flow, surfaces, losses, training, morphing, edit), not the
    views, the runs, the baselines, nor k3d / ipywidgets / Dask (a notebook imports those it uses)."""
    code = ("import sys, efis_nb; "
            "bad = [m for m in sys.modules if m.startswith(('efis_nb.viz', 'efis_nb.runs', 'efis_nb.baselines',"
            " 'k3d', 'ipywidgets', 'distributed'))]; "
            "assert not bad, bad; "
            "from efis_nb.surfaces import shapes; assert shapes.get('figure_rest', res=24).name == 'figure_rest'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
