"""Execute notebooks in place under a chosen preset and strip widget state, so they can be committed.

Usage (from the repository root)::

    python notebooks/run_notebooks.py --preset laptop notebooks/02_morphing_3d.ipynb
    python notebooks/run_notebooks.py --preset ci notebooks/*.ipynb --check   # run, do not write

What it does, per notebook:

1. sets ``$EFIS_PRESET`` (read by ``efis_nb.env_preset()`` in the notebook's parameters cell) and, with
   ``--no-progress``, ``$EFIS_PROGRESS=0``, for the kernel it starts;
2. executes every cell with nbclient in a kernel of the current Python environment (``python3`` kernel
   name, resolved to ``sys.executable``), the notebook's folder as working directory; a failing cell
   (for instance an ``assert`` of a claim) stops the run with an error and leaves the file untouched;
3. strips what makes committed notebooks heavy or noisy: ``metadata.widgets`` (saved widget state: with
   k3d it does not bring the plot back and can weigh tens of MB), widget-view outputs (a widget's view
   needs a live kernel; its short text repr, or a note, stays so a reader knows something was there;
   a progress bar's stale "0%" text becomes a note), and per-cell
   execution timestamps;
4. writes the notebook back in place (or into ``--output-dir``) and prints the wall time and file size;
5. records that wall time, for the notebook and the preset, in the runtime table of notebooks/README.md
   (between the ``<!-- runtimes -->`` markers; ``--runtimes PATH`` for another file, ``--no-runtimes`` to
   leave it alone). A ``--check`` run is timed and recorded too; a failed run records nothing. The
   notebooks state their runtime by pointing at that table, never by a typed number;
6. copies that notebook's rows of the table (every preset measured so far) into the notebook it wrote,
   between the :data:`NB_RUNTIMES_BEGIN` and :data:`RUNTIMES_END` lines of a markdown cell, so that the
   reader sees them in the notebook's first cell.

The executor knows nothing about any particular notebook; every notebook of the project uses it.
"""
from __future__ import annotations

import argparse
import datetime
import os
import re
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

PRESETS = ("ci", "laptop", "paper")
WIDGET_VIEW_MIME = "application/vnd.jupyter.widget-view+json"
WIDGET_STATE_MIME = "application/vnd.jupyter.widget-state+json"
WIDGET_NOTE = "live widget: run the notebook to use it"
PROGRESS_NOTE = "[progress bar: shown live while the notebook runs]"
_MAX_WIDGET_TEXT = 300  # widget text reprs longer than this are replaced by WIDGET_NOTE
_ADDRESS = re.compile(r" object at 0x[0-9a-fA-F]+")  # a default repr: a memory address, noise to a reader
_TQDM_TEXT = re.compile(r"^[^\n|]*?\d+%\|")  # tqdm's text repr at display time: "desc:   0%|..."
_PROGRESS_NOTES = re.compile(r"\[(\d+) progress bars: shown live while the notebook runs\]")


def strip_widget_state(nb: nbformat.NotebookNode) -> dict:
    """Remove saved widget state and widget-view outputs from ``nb`` in place.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        An executed notebook.

    Returns
    -------
    dict
        Counts of what was removed: ``{"widget_outputs": int, "timings": int, "state": bool}``.
    """
    removed = {"widget_outputs": 0, "timings": 0, "state": False}
    if "widgets" in nb.metadata:
        del nb.metadata["widgets"]
        removed["state"] = True
    for cell in nb.cells:
        if "execution" in cell.get("metadata", {}):
            del cell.metadata["execution"]
            removed["timings"] += 1
        if cell.cell_type != "code":
            continue
        kept = []
        for out in cell.get("outputs", []):
            data = out.get("data")
            if data is None or not (WIDGET_VIEW_MIME in data or WIDGET_STATE_MIME in data):
                kept.append(out)
                continue
            removed["widget_outputs"] += 1
            data.pop(WIDGET_VIEW_MIME, None)
            data.pop(WIDGET_STATE_MIME, None)
            text = data.get("text/plain", "")
            text = "".join(text) if isinstance(text, list) else text
            if _TQDM_TEXT.match(text):
                data["text/plain"] = PROGRESS_NOTE
            elif not text or len(text) > _MAX_WIDGET_TEXT or _ADDRESS.search(text):
                data["text/plain"] = WIDGET_NOTE
            # keep other rich representations (images, html) that some widgets also provide
            kept.append(out)
        cell.outputs = _merge_progress_notes(kept)
    return removed


def _is_progress_note(out) -> bool:
    data = out.get("data") or {}
    text = data.get("text/plain", "")
    text = "".join(text) if isinstance(text, list) else text
    return set(data) == {"text/plain"} and (text == PROGRESS_NOTE or bool(_PROGRESS_NOTES.fullmatch(text)))


def _merge_progress_notes(outputs: list) -> list:
    """Consecutive progress-bar notes of a cell as one line ("[3 progress bars: ...]"): a cell that trains
    a dozen morphs would otherwise show a dozen identical lines."""
    merged, run = [], []

    def flush():
        if len(run) > 1:
            run[0]["data"]["text/plain"] = f"[{len(run)} progress bars: shown live while the notebook runs]"
        if run:
            merged.append(run[0])
        run.clear()

    for out in outputs:
        if _is_progress_note(out):        # a note that already stands for n bars counts n times
            m = _PROGRESS_NOTES.fullmatch("".join(out["data"]["text/plain"]))
            run.extend([out] * (int(m.group(1)) if m else 1))
            continue
        flush()
        merged.append(out)
    flush()
    return merged


def run_notebook(path: Path, *, preset: str, timeout: int = 1200, output_dir: Path | None = None,
                 write: bool = True, progress: bool = True) -> dict:
    """Execute one notebook under ``preset`` and write it back stripped of widget state.

    Parameters
    ----------
    path : Path
        The ``.ipynb`` file.
    preset : str
        One of ``ci``, ``laptop``, ``paper``; exported as ``$EFIS_PRESET`` to the kernel.
    timeout : int
        Seconds allowed per cell.
    output_dir : Path or None
        Where to write the executed notebook; ``None`` writes it in place.
    write : bool
        ``False`` executes only (a check that every cell and every ``assert`` passes).
    progress : bool
        ``False`` sets ``$EFIS_PROGRESS=0`` so the package's progress bars stay hidden.

    Returns
    -------
    dict
        ``{"path", "seconds", "bytes", "removed"}``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"expected an existing .ipynb file, got {str(path)!r}")
    if path.suffix != ".ipynb":
        raise ValueError(f"expected a .ipynb file, got {str(path)!r}")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    nb = nbformat.read(path, as_version=4)
    saved_env = {k: os.environ.get(k) for k in ("EFIS_PRESET", "EFIS_PROGRESS")}
    os.environ["EFIS_PRESET"] = preset
    if not progress:
        os.environ["EFIS_PROGRESS"] = "0"
    start = time.perf_counter()
    try:
        client = NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                                resources={"metadata": {"path": str(path.parent.resolve())}})
        client.execute()
    finally:
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    seconds = time.perf_counter() - start
    removed = strip_widget_state(nb)
    # the kernelspec of the machine that ran it says nothing useful to a reader
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3 (ipykernel)",
                                 "language": "python"}
    target = path if output_dir is None else Path(output_dir) / path.name
    n_bytes = len(nbformat.writes(nb))
    if write:
        target.parent.mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, target)
    return {"path": str(target), "seconds": seconds, "bytes": n_bytes, "removed": removed}


RUNTIMES_BEGIN = "<!-- runtimes: measured by notebooks/run_notebooks.py, which rewrites this table -->"
RUNTIMES_END = "<!-- runtimes: end -->"
_RUNTIME_HEADER = ("| notebook | preset | wall time | measured on | date |", "|---|---|---|---|---|")
DEFAULT_RUNTIMES = Path(__file__).resolve().parent / "README.md"


def machine() -> str:
    """A short description of what ran the notebook: CPU cores, the GPU when torch sees one, and the
    machine's 5-minute load average at the end of the run (a shared, busy machine runs slower)."""
    desc = f"{os.cpu_count()}-core CPU"
    try:
        import torch
        if torch.cuda.is_available():
            desc += f", {torch.cuda.get_device_name(0)}"
    except ImportError:  # pragma: no cover - the project always has torch
        pass
    if hasattr(os, "getloadavg"):
        desc += f", load {os.getloadavg()[1]:.1f}"
    return desc


def _format_seconds(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min ({seconds:.0f} s)"


def record_runtime(readme: Path, notebook: str, preset: str, seconds: float, *, on: str | None = None,
                   date: str | None = None) -> str:
    """Write (or replace) the row of ``notebook`` under ``preset`` in the runtime table of ``readme``.

    The table sits between :data:`RUNTIMES_BEGIN` and :data:`RUNTIMES_END`; rows are kept sorted by
    notebook, then by preset in the order ci, laptop, paper. Returns the new table's text.
    """
    readme = Path(readme)
    text = readme.read_text()
    if RUNTIMES_BEGIN not in text or RUNTIMES_END not in text:
        raise ValueError(f"{readme} has no runtime table: expected the lines {RUNTIMES_BEGIN!r} and "
                         f"{RUNTIMES_END!r} around it")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    if not seconds >= 0:
        raise ValueError(f"seconds must be a non-negative number, got {seconds!r}")
    head, rest = text.split(RUNTIMES_BEGIN, 1)
    body, tail = rest.split(RUNTIMES_END, 1)
    rows = {}
    for line in body.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and line.strip() not in _RUNTIME_HEADER and cells[1] in PRESETS:
            rows[(cells[0], cells[1])] = cells
    rows[(notebook, preset)] = [notebook, preset, _format_seconds(seconds), on or machine(),
                                date or datetime.date.today().isoformat()]
    order = sorted(rows, key=lambda k: (k[0], PRESETS.index(k[1])))
    table = "\n".join(_RUNTIME_HEADER + tuple("| " + " | ".join(rows[k]) + " |" for k in order))
    readme.write_text(f"{head}{RUNTIMES_BEGIN}\n{table}\n{RUNTIMES_END}{tail}")
    return table


NB_RUNTIMES_BEGIN = "<!-- runtimes of this notebook: written by notebooks/run_notebooks.py -->"


def fill_notebook_runtimes(path: Path, table: str) -> bool:
    """Copy the rows of ``table`` (a runtime table's text) that name the notebook at ``path`` into its
    markdown cell that holds :data:`NB_RUNTIMES_BEGIN` ... :data:`RUNTIMES_END`. Returns whether the
    notebook had such a block (and was rewritten)."""
    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    rows = [line for line in table.splitlines() if line.startswith(f"| {path.name} |")]
    lines = ["| preset | wall time | measured on | date |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(c.strip() for c in row.strip().strip("|").split("|")[1:]) + " |" for row in rows]
    for cell in nb.cells:
        src = cell.source
        if cell.cell_type == "markdown" and NB_RUNTIMES_BEGIN in src and RUNTIMES_END in src.split(NB_RUNTIMES_BEGIN, 1)[1]:
            head, rest = src.split(NB_RUNTIMES_BEGIN, 1)
            tail = rest.split(RUNTIMES_END, 1)[1]
            cell.source = f"{head}{NB_RUNTIMES_BEGIN}\n" + "\n".join(lines) + f"\n{RUNTIMES_END}{tail}"
            nbformat.write(nb, path)
            return True
    return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="+", type=Path, help=".ipynb files to execute")
    parser.add_argument("--preset", default="laptop", choices=PRESETS,
                        help="EFIS_PRESET for the kernel (default: laptop, what is committed)")
    parser.add_argument("--timeout", type=int, default=1200, help="seconds allowed per cell")
    parser.add_argument("--output-dir", type=Path, default=None, help="write here instead of in place")
    parser.add_argument("--check", action="store_true", help="execute only, write nothing")
    parser.add_argument("--no-progress", action="store_true", help="hide the package's progress bars")
    parser.add_argument("--runtimes", type=Path, default=DEFAULT_RUNTIMES,
                        help="markdown file whose runtime table gets the measured wall times (default: "
                             "notebooks/README.md)")
    parser.add_argument("--no-runtimes", action="store_true", help="do not record the wall times")
    args = parser.parse_args(argv)
    for nb_path in args.notebooks:
        print(f"[run_notebooks] {nb_path} (preset={args.preset}) ...", flush=True)
        info = run_notebook(nb_path, preset=args.preset, timeout=args.timeout, output_dir=args.output_dir,
                            write=not args.check, progress=not args.no_progress)
        r = info["removed"]
        action = "checked" if args.check else f"wrote {info['path']}"
        print(f"[run_notebooks] {action}: {info['seconds']:.1f} s, {info['bytes'] / 1e6:.2f} MB; "
              f"stripped {r['widget_outputs']} widget outputs, widget state: {r['state']}", flush=True)
        if not args.no_runtimes:
            table = record_runtime(args.runtimes, Path(nb_path).name, args.preset, info["seconds"])
            print(f"[run_notebooks] recorded {info['seconds']:.0f} s ({args.preset}) in {args.runtimes}", flush=True)
            if not args.check and fill_notebook_runtimes(Path(info["path"]), table):
                print(f"[run_notebooks] copied its runtimes into {info['path']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
