"""environment.yml (conda) and pyproject.toml (pip) describe the same environment."""
import re
import sys
from pathlib import Path

import yaml

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
# PyPI name -> conda-forge name, where they differ.
CONDA_NAME = {"torch": "pytorch", "point-cloud-utils": "point_cloud_utils"}


def _split(req):
    m = re.match(r"^\s*([A-Za-z0-9_.\-]+)\s*(.*)$", req)
    return m.group(1).lower(), m.group(2).replace(" ", "")


def test_environment_yml_matches_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    pip_reqs = dict(_split(r) for r in project["dependencies"] + extras["test"] + extras["lab"])
    expected = {CONDA_NAME.get(k, k): v for k, v in pip_reqs.items()}
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    conda = dict(_split(d) for d in env["dependencies"] if isinstance(d, str))
    conda.pop("python")
    conda.pop("pip", None)
    assert conda == expected, (
        f"environment.yml and pyproject.toml differ: only in environment.yml "
        f"{sorted(set(conda) - set(expected))}, only in pyproject {sorted(set(expected) - set(conda))}, "
        f"different bounds {sorted(k for k in set(conda) & set(expected) if conda[k] != expected[k])}")
    assert project["requires-python"] == ">=" + env["dependencies"][0].split(">=")[1]
    assert "conda-forge" in env["channels"]


def test_torch_requirement_is_a_plain_lower_bound():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    torch_req = [r for r in project["dependencies"] if r.startswith("torch")][0]
    assert re.fullmatch(r"torch>=[0-9.]+", torch_req.replace(" ", "")), torch_req


def test_readme_maps_every_module_and_notebook():
    """README.md's maps name every folder and every module of efis_nb/ (as ``folder/module.py``) and every
    notebook (newcomers find their way by them)."""
    readme = (ROOT / "README.md").read_text()
    pkg = ROOT / "efis_nb"
    modules = [f"{p.parent.name}/" for p in pkg.glob("*/__init__.py")]
    modules += [p.relative_to(pkg).as_posix() for p in pkg.glob("*/*.py") if p.name != "__init__.py"]
    notebooks = [p.name for p in (ROOT / "notebooks").glob("*.ipynb")]
    missing = [m for m in modules if f"`{m}`" not in readme]
    missing += [nb for nb in notebooks if nb not in readme]
    assert modules and notebooks and not missing, f"README.md does not mention {missing}"
