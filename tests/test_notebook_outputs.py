"""What a reader of the committed notebooks sees without a kernel (GitHub, nbconvert), and the executor
that writes those notebooks.

* No committed notebook holds an absolute path of any machine (a warning's source path, a resolved
  folder) or a default repr with a memory address (``<k3d.plot.Plot object at 0x...>``).
* Every widget output has a picture (``image/png``) or says in one line that it is a live widget.
* The executor (notebooks/run_notebooks.py) records the wall time it measured in the runtime table of
  notebooks/README.md, one row per notebook and preset, and keeps a widget's picture when it strips the
  widget's view.
"""
from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9]*.ipynb"))
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"

# an absolute path: a POSIX root folder that machines use for homes, checkouts, temporary files and
# installs, or a Windows drive; not preceded by a word character, a dot or another slash (URLs, "a/b")
ABSOLUTE_PATH = re.compile(r"(?<![\w./:])/(?:home|Users|root|work|tmp|usr|opt|var|mnt|srv|private|scratch|"
                           r"Volumes|media|data|lustre|gpfs|nfs|site-packages)/|(?<![\w])[A-Za-z]:\\[\w.]|file://")
ADDRESS = re.compile(r"object at 0x[0-9a-fA-F]+")


def _texts(nb: dict):
    """(where, text) for every source and every textual output of a notebook (not the base64 images)."""
    for k, cell in enumerate(nb["cells"]):
        yield f"cell {k} source", "".join(cell["source"])
        for j, out in enumerate(cell.get("outputs", [])):
            where = f"cell {k} output {j}"
            if "text" in out:
                yield where, "".join(out["text"])
            for mime, value in out.get("data", {}).items():
                if mime.startswith("text/"):
                    yield f"{where} {mime}", "".join(value) if isinstance(value, list) else str(value)
            if "traceback" in out:
                yield where, "\n".join(out["traceback"])


def _load(path: Path) -> dict:
    return json.loads(path.read_text())


def test_the_notebooks_are_found():
    assert [p.name for p in NOTEBOOKS][:2] == ["01_flows_2d.ipynb", "02_morphing_3d.ipynb"]


def test_the_path_pattern_finds_what_it_should():
    hits = ["/work/main/efis_nb/morphing/task.py:924: TrainingWarning", "no pair in /home/ann/data/prepared",
            "C:\\Users\\ann\\x.py", "see /tmp/ipykernel_12/3.py", "/Users/bob/efis/train.py"]
    misses = ["phi((x, t0), t) = a/b", "https://github.com/a/b", "../out/02_morph_snapshot.html",
              "data/prepared", "ratio 0.5/1.0/2.0", "(0.7 - 0.35)/2"]
    assert all(ABSOLUTE_PATH.search(h) for h in hits), [h for h in hits if not ABSOLUTE_PATH.search(h)]
    assert not any(ABSOLUTE_PATH.search(m) for m in misses), [m for m in misses if ABSOLUTE_PATH.search(m)]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_no_absolute_path_and_no_memory_address(path):
    bad = [f"{where}: {m.group(0)!r} in ...{text[max(0, m.start() - 60):m.end() + 40]!r}..."
           for where, text in _texts(_load(path))
           for m in list(ABSOLUTE_PATH.finditer(text)) + list(ADDRESS.finditer(text))]
    assert not bad, f"{path.name} shows a machine's path or a memory address to its readers:\n" + "\n".join(bad)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_widget_outputs_carry_no_saved_state_and_say_what_they_are(path):
    nb = _load(path)
    assert "widgets" not in nb.get("metadata", {}), "saved widget state: strip it with the executor"
    for k, cell in enumerate(nb["cells"]):
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            text = "".join(data.get("text/plain", ""))
            assert WIDGET_VIEW not in data, f"cell {k}: a widget view, which needs a kernel: run the executor"
            if text.startswith("live widget"):
                assert "\n" not in text.strip(), f"cell {k}: the widget note must be one line"


def _executor():
    spec = importlib.util.spec_from_file_location("run_notebooks", REPO / "notebooks" / "run_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_readme_has_the_runtime_table():
    ex = _executor()
    text = (REPO / "notebooks" / "README.md").read_text()
    assert text.count(ex.RUNTIMES_BEGIN) == 1 and text.count(ex.RUNTIMES_END) == 1


def test_the_executor_records_each_notebook_and_preset_once(tmp_path):
    ex = _executor()
    readme = tmp_path / "README.md"
    readme.write_text(f"# N\n\nbefore\n\n{ex.RUNTIMES_BEGIN}\n{ex.RUNTIMES_END}\n\nafter\n")
    ex.record_runtime(readme, "02_b.ipynb", "laptop", 212.4, on="2-core CPU", date="2026-01-02")
    ex.record_runtime(readme, "01_a.ipynb", "laptop", 95.0, on="2-core CPU", date="2026-01-02")
    ex.record_runtime(readme, "02_b.ipynb", "ci", 84.6, on="2-core CPU", date="2026-01-02")
    table = ex.record_runtime(readme, "02_b.ipynb", "laptop", 180.0, on="16-core CPU", date="2026-01-03")
    rows = [line for line in table.splitlines()[2:]]
    assert rows == ["| 01_a.ipynb | laptop | 1.6 min (95 s) | 2-core CPU | 2026-01-02 |",
                    "| 02_b.ipynb | ci | 85 s | 2-core CPU | 2026-01-02 |",
                    "| 02_b.ipynb | laptop | 3.0 min (180 s) | 16-core CPU | 2026-01-03 |"]
    text = readme.read_text()
    assert text.startswith("# N\n\nbefore\n\n") and text.endswith("\n\nafter\n") and text.count("| 02_b.ipynb |") == 2
    with pytest.raises(ValueError, match="preset"):
        ex.record_runtime(readme, "01_a.ipynb", "fast", 1.0)
    plain = tmp_path / "plain.md"
    plain.write_text("no table here\n")
    with pytest.raises(ValueError, match="runtime table"):
        ex.record_runtime(plain, "01_a.ipynb", "ci", 1.0)


def test_the_executor_keeps_a_widgets_picture_and_drops_its_view():
    import nbformat

    ex = _executor()
    nb = nbformat.v4.new_notebook()
    cell = nbformat.v4.new_code_cell("display(w)")
    cell.outputs = [nbformat.v4.new_output("display_data", data={
        WIDGET_VIEW: {"model_id": "abc", "version_major": 2, "version_minor": 0},
        "image/png": "iVBORw0KGgo=", "text/plain": "live widget: run the notebook to scrub"}),
        nbformat.v4.new_output("display_data", data={
            WIDGET_VIEW: {"model_id": "def", "version_major": 2, "version_minor": 0},
            "text/plain": "HBox(children=(<k3d.plot.Plot object at 0x7f00>,))"})]
    nb.cells.append(cell)
    nb.metadata["widgets"] = {"state": {}}
    removed = ex.strip_widget_state(nb)
    assert removed["widget_outputs"] == 2 and removed["state"]
    first, second = (o["data"] for o in nb.cells[0].outputs)
    assert first == {"image/png": "iVBORw0KGgo=", "text/plain": "live widget: run the notebook to scrub"}
    assert second == {"text/plain": ex.WIDGET_NOTE}


def test_the_executor_copies_a_notebooks_runtimes_into_it(tmp_path):
    import nbformat

    ex = _executor()
    readme = tmp_path / "README.md"
    readme.write_text(f"{ex.RUNTIMES_BEGIN}\n{ex.RUNTIMES_END}\n")
    ex.record_runtime(readme, "01_a.ipynb", "ci", 30.0, on="2-core CPU", date="2026-01-02")
    ex.record_runtime(readme, "02_b.ipynb", "laptop", 200.0, on="2-core CPU", date="2026-01-02")
    table = ex.record_runtime(readme, "01_a.ipynb", "laptop", 120.0, on="2-core CPU", date="2026-01-03")
    first = f"# A\n\nRuntimes:\n\n{ex.NB_RUNTIMES_BEGIN}\n| stale |\n{ex.RUNTIMES_END}\n\nmore"
    path = tmp_path / "01_a.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell(first)]), path)
    assert ex.fill_notebook_runtimes(path, table)
    text = nbformat.read(path, as_version=4).cells[0].source
    assert text.startswith("# A\n\nRuntimes:\n\n") and text.endswith(f"{ex.RUNTIMES_END}\n\nmore")
    assert "| ci | 30 s | 2-core CPU | 2026-01-02 |" in text and "| laptop | 2.0 min (120 s) | 2-core CPU | 2026-01-03 |" in text
    assert "stale" not in text and "02_b" not in text and "200 s" not in text
    other = tmp_path / "03_c.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# C")]), other)
    assert not ex.fill_notebook_runtimes(other, table)            # no block: the notebook is left alone


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_each_notebook_is_a_lesson(path):
    """Prerequisites and the executor's runtimes first; a from-scratch cell; a summary and exercises with
    their expected outcomes at the end."""
    ex = _executor()
    md = ["".join(c["source"]) for c in _load(path)["cells"] if c["cell_type"] == "markdown"]
    assert "**Prerequisites**" in md[0] and ex.NB_RUNTIMES_BEGIN in md[0] and ex.RUNTIMES_END in md[0]
    rows = md[0].split(ex.NB_RUNTIMES_BEGIN, 1)[1].split(ex.RUNTIMES_END, 1)[0].strip().splitlines()
    assert any(r.startswith("| laptop |") for r in rows), "no laptop runtime copied in by the executor"
    assert any("From scratch" in m for m in md), "no from-scratch cell"
    assert any(m.startswith("## Summary") for m in md)
    exercises = [m for m in md if m.startswith("## Exercises")]
    assert len(exercises) == 1 and exercises[0].count("Expected outcome") >= 2


def test_the_executor_merges_a_cells_consecutive_progress_notes():
    import nbformat

    ex = _executor()
    bar = {"application/vnd.jupyter.widget-view+json": {"model_id": "x"}, "text/plain": "step:   0%|  | 0/5"}
    outs = [nbformat.v4.new_output("display_data", data=dict(bar)) for _ in range(3)]
    outs.insert(2, nbformat.v4.new_output("stream", name="stdout", text="between\n"))
    outs += [nbformat.v4.new_output("display_data", data=dict(bar)) for _ in range(2)]
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x", outputs=outs)])
    ex.strip_widget_state(nb)
    texts = [o.get("text") or o["data"]["text/plain"] for o in nb.cells[0].outputs]
    assert texts == ["[2 progress bars: shown live while the notebook runs]", "between\n",
                     "[3 progress bars: shown live while the notebook runs]"]
    ex.strip_widget_state(nb)                                       # running it again changes nothing
    assert [o.get("text") or o["data"]["text/plain"] for o in nb.cells[0].outputs] == texts
