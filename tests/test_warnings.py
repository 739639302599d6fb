"""The package's warnings print as one line, without the source path of the machine that ran them."""
import os
import subprocess
import sys
import warnings
from pathlib import Path

import efis_nb
from efis_nb.util import device

REPO = Path(__file__).resolve().parents[1]

# Warnings as a notebook kernel prints them: default filters, written to stderr by the warnings module
# (pytest records warnings itself, so the check runs in a fresh interpreter).
SCRIPT = """
import warnings
import numpy as np
import efis_nb
from efis_nb.surfaces import meshing
from efis_nb.training.trainer import TrainingWarning
meshing.extract_mesh(np.ones((6, 6, 6)), allow_empty=True)          # raised inside efis_nb
warnings.warn("step 51: loss exploded", TrainingWarning)            # a warning class of efis_nb
warnings.warn("somebody else's", UserWarning)                       # not the package's: unchanged
"""


def test_package_warnings_are_one_line_without_a_path():
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    err = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                         timeout=300, check=True).stderr.splitlines()
    assert err[0].startswith("UserWarning: level 0.0 is not crossed: all field values"), err
    assert err[1] == "TrainingWarning: step 51: loss exploded", err
    # a warning of other code keeps Python's format: "<file>:<line>: UserWarning: ..." (the source line
    # follows it when there is a file to read it from; "python -c" has none)
    assert err[2].startswith("<string>:9: UserWarning: somebody else's") and len(err) == 3, err
    assert not any(str(REPO) in line or ".py:" in line for line in err[:2]), err


def test_installing_twice_wraps_once():
    before = warnings.formatwarning
    device.short_warnings()
    efis_nb.short_warnings()
    assert warnings.formatwarning is before and getattr(before, "_efis_short", False)


def test_progress_follows_the_switch(monkeypatch):
    monkeypatch.setenv("EFIS_PROGRESS", "0")
    assert device.progress(range(3)).disable
    monkeypatch.setenv("EFIS_PROGRESS", "1")
    bar = device.progress(range(3), desc="x")
    assert not bar.disable and list(bar) == [0, 1, 2]
