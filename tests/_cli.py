"""Helpers shared by the tests that drive the command line (test_runs.py, test_cli_edit.py)."""
import os
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def write(path: Path, data) -> Path:
    """Write a config (a dict, as YAML, or a str as is) to ``path``."""
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


def cli_env() -> dict:
    """The environment of a ``python -m efis_nb`` subprocess: this checkout first, no progress bars."""
    env = dict(os.environ, EFIS_PROGRESS="0")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env
