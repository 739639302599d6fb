"""Notebook 02 in a real browser: JupyterLab + headless Chromium (software WebGL), driven by Playwright.

What only a browser can show, on a 1280 x 800 screen:

* (the ablation sections, :data:`ABLATION_SECTIONS`, static figures only, are left out of the copy)
* the widgets fit: the 2D scrubber's picture (shown at the size it was rendered, not stretched) and its
  slider, above it, are both on screen at once, and so are the 3D scrubber's and live view's canvas and
  slider (a cell appended to the copy of the notebook builds a 2D scrubber: notebook 01 is too long to
  run here);
* every widget output carries a static picture (``image/png``) and one plain line, and the notebook as
  GitHub / nbconvert show it (widget views stripped by the executor) has a picture for every widget;
* the k3d views draw a shape; the time slider (its frame index jslinked to ``plot.time``, no kernel round
  trip; moved with the keyboard, its readout shows t) changes the picture, and slider event -> k3d draw
  call stays under ``DRAW_CALL_BOUND_MS`` (what the package controls; the software-WebGL compositing after
  it is reported separately, not bounded); Play runs in the browser: with the kernel asleep, a click on
  Play moves the slider's t and changes the picture before the kernel wakes;
* the live view agrees with itself: after ``live.update(0.25)`` its slider reads 0.250; a move shows
  "computing" until the new mesh arrives, a burst of moves is computed only in part (stale requests
  dropped) and ends on the last one; its mode buttons show their whole labels (none cut to "bac...");
* the training progress bars (shown: ``EFIS_PROGRESS=1`` for the lab) keep their text on one line, with the
  file browser open; the in-place updates (padded arrays, vertices sent before indices)
  draw the right mesh rather than new indices on old vertices. The time per move is reported (measured
  in the browser), not bounded: the machine may be shared.

The test starts its own JupyterLab (loopback only, random port and token, config/data/runtime/settings
in tmp_path) and its own Chromium, runs every cell of a copy of the notebook under ``EFIS_PRESET=ci``,
checks screenshots with numpy, and stops both by their process ids.

Skipped, with the reason, where /usr/bin/chromium, Playwright or JupyterLab is missing. Never run
``playwright install``: Playwright drives Debian's chromium (``apt-get install chromium``).
"""
from __future__ import annotations

import io
import json
import os
import re
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "02_morphing_3d.ipynb"
# software WebGL2 (SwiftShader) and a quiet start, as measured in this kind of container
CHROMIUM_FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--window-size=1280,800", "--hide-scrollbars"]
VIEWPORT = {"width": 1280, "height": 800}
RUN_ALL_TIMEOUT_S = 480
# Slider Enter -> k3d's first WebGL draw call (readout -> slider model -> jslink -> plot.time -> k3d), the
# part of a scrub the package controls: measured 12-22 ms on a quiet machine and up to ~60 ms on a
# loaded one (see the printed numbers); the bound leaves a wide margin and still fails if scrubbing went
# through the kernel or re-sent the meshes (hundreds of ms).
DRAW_CALL_BOUND_MS = 250
STATIC_LINE = "live widget: run the notebook to scrub"
# Appended to the copy of the notebook: a 2D scrubber (notebook 01's widget) on an untrained, perturbed flow.
EXTRA_CELL = """from efis_nb import EFISFlow
from efis_nb.surfaces.implicit import Circle, Star
from efis_nb.viz import view2d
flow_2d = EFISFlow(2, "ci").perturb_(0.05, torch.Generator().manual_seed(0))
scrubber_2d = view2d.scrub(fields.MorphField(flow_2d, Circle(0.6), Star(5, 0.8, 0.4)), np.linspace(0, 1, 5),
                          res=64, progress=False)
display(scrubber_2d)"""


def _requirements():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"browser test skipped: {CHROMIUM} not found (Debian: apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("browser test skipped: the Python package playwright is missing (pip install playwright; "
                    "do not run `playwright install`, the test uses Debian's chromium)")
    try:
        import jupyterlab  # noqa: F401
    except ImportError:
        pytest.skip("browser test skipped: jupyterlab is not installed (pip install jupyterlab)")
    if not NOTEBOOK.is_file():
        pytest.fail(f"notebook missing: {NOTEBOOK}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen | None, name: str) -> None:
    """Stop a process this test started (and the children in its own session) by its id."""
    if proc is None or proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)          # the session leader's group: only what this test started
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue
    raise RuntimeError(f"could not stop {name} (pid {proc.pid})")


def _tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no log)"


def _start_lab(tmp: Path, root: Path, port: int, token: str) -> subprocess.Popen:
    settings = tmp / "lab-settings"
    for rel, value in (("@jupyterlab/apputils-extension/notification.jupyterlab-settings",
                        {"fetchNews": "false", "checkForUpdates": False}),
                       # every cell stays in the DOM, so off-screen widgets render too
                       ("@jupyterlab/notebook-extension/tracker.jupyterlab-settings", {"windowingMode": "none"})):
        f = settings / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(value))
    env = dict(os.environ, EFIS_PRESET="ci", EFIS_PROGRESS="1", JUPYTER_CONFIG_DIR=str(tmp / "jconfig"),
               JUPYTER_DATA_DIR=str(tmp / "jdata"), JUPYTER_RUNTIME_DIR=str(tmp / "jruntime"),
               JUPYTERLAB_SETTINGS_DIR=str(settings), JUPYTERLAB_WORKSPACES_DIR=str(tmp / "lab-workspaces"),
               IPYTHONDIR=str(tmp / "ipython"))
    cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", "--ip=127.0.0.1", f"--port={port}",
           "--port-retries=0", "--allow-root", f"--ServerApp.token={token}", "--ServerApp.password=",
           f"--ServerApp.root_dir={root}", "--LabApp.expose_app_in_browser=True"]
    with open(tmp / "lab.log", "w") as log:          # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=root,
                                start_new_session=True)


def _wait_lab(proc: subprocess.Popen, port: int, token: str, log: Path, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    url = f"http://127.0.0.1:{port}/api/status"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"JupyterLab exited with code {proc.returncode}:\n{_tail(log)}")
        try:
            req = urllib.request.Request(url, headers={"Authorization": f"token {token}"})
            with urllib.request.urlopen(req, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    pytest.fail(f"JupyterLab did not answer on port {port} within {timeout:.0f} s:\n{_tail(log)}")


def _start_chromium(tmp: Path) -> tuple[subprocess.Popen, int]:
    profile = tmp / "chromium-profile"
    with open(tmp / "chromium.log", "w") as log:
        proc = subprocess.Popen([CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                                 "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1", "about:blank"],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"chromium exited with code {proc.returncode}:\n{_tail(tmp / 'chromium.log')}")
        if port_file.is_file() and port_file.read_text().strip():
            return proc, int(port_file.read_text().split()[0])
        time.sleep(0.1)
    _stop(proc, "chromium")
    pytest.fail(f"chromium did not open its DevTools port:\n{_tail(tmp / 'chromium.log')}")


def _png(data: bytes) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.int16)   # (H, W, 3)


def _save(tmp: Path, images: dict) -> None:
    """Keep the screenshots beside the logs (tmp_path/shots/*.png), for a look when a check fails."""
    from PIL import Image
    (tmp / "shots").mkdir(exist_ok=True)
    for name, img in images.items():
        Image.fromarray(img.astype(np.uint8)).save(tmp / "shots" / f"{name}.png")


def _morph_pixels(img: np.ndarray) -> np.ndarray:
    """Mask of the morph's blue (0x3b7dd8, shaded) pixels."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > r + 40) & (b > g + 10) & (b > 60)


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute RGB difference of two screenshots, in 0..255."""
    assert a.shape == b.shape, f"screenshots of different sizes: {a.shape} vs {b.shape}"
    return float(np.abs(a - b).mean())


def _foreground(img: np.ndarray) -> np.ndarray:
    """Pixels of the drawn shapes: not the white background, not k3d's dark grey menu panel."""
    total, spread = img.sum(-1), img.max(-1) - img.min(-1)
    return (total < 735) & ~((spread < 16) & (total < 300))


def _changed_share(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the shapes' pixels (in either picture) whose colour changed visibly between a and b."""
    assert a.shape == b.shape, f"screenshots of different sizes: {a.shape} vs {b.shape}"
    fg = _foreground(a) | _foreground(b)
    if not fg.any():
        return 0.0
    return float((np.abs(a - b).sum(-1) > 30)[fg].mean())


# Notebook state, read from the JupyterLab application object.
JS_STATE = """() => {
  const app = window.jupyterapp;
  const panel = app && app.shell.currentWidget;
  if (!panel || !panel.content || !panel.content.model || !panel.sessionContext) return {ready: false};
  const kernel = panel.sessionContext.session && panel.sessionContext.session.kernel;
  const cells = panel.content.model.cells;
  let n = 0, done = 0; const errors = [];
  for (let i = 0; i < cells.length; i++) {
    const c = cells.get(i);
    if (c.type !== 'code') continue;
    n++;
    if (c.executionCount !== null) done++;
    for (let j = 0; j < c.outputs.length; j++) {
      const o = c.outputs.get(j).toJSON();
      if (o.output_type === 'error') errors.push(`cell ${i}: ${o.ename}: ${o.evalue}`);
    }
  }
  return {ready: !!kernel, status: kernel ? kernel.status : 'none', n, done, errors};
}"""

# Mark the biggest canvas inside a widget (the k3d WebGL canvas) so that Playwright can screenshot it.
JS_MARK_CANVAS = """([sel, mark]) => {
  const box = document.querySelector(sel);
  if (!box) return 0;
  let best = null, area = 0;
  for (const c of box.querySelectorAll('canvas')) {
    const r = c.getBoundingClientRect();
    if (r.width * r.height > area) { area = r.width * r.height; best = c; }
  }
  if (best) best.setAttribute('data-efis-canvas', mark);
  return area;
}"""

# Watch a canvas frame by frame from the next Enter key press until its pixels change. Times are
# performance.now(): t0 of the keydown, tdraw of k3d's first WebGL draw call after it (the widget pipeline:
# readout -> slider model -> jslink -> plot.time -> k3d), t1 of the first animation frame whose pixels differ
# (tdraw plus the browser's compositing, which is slow with software WebGL).
JS_WATCH = """(mark) => {
  const canvas = document.querySelector(`[data-efis-canvas="${mark}"]`);
  const gl = canvas.getContext('webgl2');
  if (gl && !gl.__efisWrapped) {
    gl.__efisWrapped = true;
    for (const fn of ['drawElements', 'drawArrays', 'drawElementsInstanced', 'drawArraysInstanced']) {
      const orig = gl[fn].bind(gl);
      gl[fn] = (...args) => { const w = window.__efisWatch;
        if (w && w.t0 !== null && w.tdraw === null) w.tdraw = performance.now(); return orig(...args); };
    }
  }
  const off = document.createElement('canvas'); off.width = 128; off.height = 128;
  const ctx = off.getContext('2d', {willReadFrequently: true});
  const sig = () => { ctx.clearRect(0, 0, 128, 128); ctx.drawImage(canvas, 0, 0, 128, 128);
                      return ctx.getImageData(0, 0, 128, 128).data; };
  const base = sig();
  const w = window.__efisWatch = {t0: null, tdraw: null, t1: null, frames: 0, changed: 0};
  const keys = ['Enter', 'Home', 'End', 'ArrowLeft', 'ArrowRight'];
  const onKey = (e) => { if (keys.includes(e.key) && w.t0 === null) w.t0 = performance.now(); };
  document.addEventListener('keydown', onKey, true);
  const loop = () => {
    if (w.t0 !== null) {
      w.frames++;
      const s = sig(); let n = 0;
      for (let i = 0; i < s.length; i += 4)
        if (Math.abs(s[i] - base[i]) + Math.abs(s[i + 1] - base[i + 1]) + Math.abs(s[i + 2] - base[i + 2]) > 30) n++;
      if (n > 30) {
        w.t1 = performance.now(); w.changed = n; document.removeEventListener('keydown', onKey, true); return;
      }
      if (performance.now() - w.t0 > 30000) { document.removeEventListener('keydown', onKey, true); return; }
    }
    requestAnimationFrame(loop);
  };
  requestAnimationFrame(loop);
  return true;
}"""


# Watch the scrubber after a click on Play: the first animation frame whose slider readout differs from
# the one before the click and whose pixels changed, and the kernel's status at that moment.
JS_WATCH_PLAY = """(mark) => {
  const canvas = document.querySelector(`[data-efis-canvas="${mark}"]`);
  const box = document.querySelector('.efis-scrubber');
  const readout = () => box.querySelector('.widget-readout').textContent.trim();
  const kernel = () => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel.status;
  const off = document.createElement('canvas'); off.width = 128; off.height = 128;
  const ctx = off.getContext('2d', {willReadFrequently: true});
  const sig = () => { ctx.clearRect(0, 0, 128, 128); ctx.drawImage(canvas, 0, 0, 128, 128);
                      return ctx.getImageData(0, 0, 128, 128).data; };
  const base = sig();
  const w = window.__efisPlay = {r0: readout(), readout: null, kernel: null, changed: 0, done: false};
  const loop = () => {
    const s = sig(); let n = 0;
    for (let i = 0; i < s.length; i += 4)
      if (Math.abs(s[i] - base[i]) + Math.abs(s[i + 1] - base[i + 1]) + Math.abs(s[i + 2] - base[i + 2]) > 30) n++;
    if (n > 30 && readout() !== w.r0) {
      w.readout = readout(); w.kernel = kernel(); w.changed = n; w.done = true; return;
    }
    requestAnimationFrame(loop);
  };
  requestAnimationFrame(loop);
  return w.r0;
}"""

JS_KERNEL_STATUS = "() => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel.status"

# Keep the notebook's kernel busy for a while (an execute request of its own, no output in any cell).
JS_SLEEP_KERNEL = """(seconds) => {
  const kernel = window.jupyterapp.shell.currentWidget.sessionContext.session.kernel;
  kernel.requestExecute({code: `import time; time.sleep(${seconds})`, silent: true, store_history: false});
  return true;
}"""

# Type values into a slider's readout and press Enter after each, ``gap`` ms apart (a quick drag), inside the page.
JS_TYPE_BURST = """async ([box, values, gap]) => {
  const r = document.querySelector(`${box} .widget-readout`);
  for (const v of values) {
    r.textContent = v;
    const e = new KeyboardEvent('keydown', {key: 'Enter', bubbles: true, cancelable: true});
    Object.defineProperty(e, 'keyCode', {get: () => 13});      // what ipywidgets' readout handler reads
    r.dispatchEvent(e);
    await new Promise((done) => setTimeout(done, gap));
  }
  return r.textContent;
}"""

# Every progress bar (tqdm's widget: an HBox of a description, the bar and its text): its text and on how many lines
# the text is laid out (distinct tops of its line boxes).
JS_PROGRESS_LINES = """() => [...document.querySelectorAll('.widget-hprogress')].map(p => {
  const texts = p.parentElement.querySelectorAll('.widget-html-content');
  const html = texts[texts.length - 1];
  if (!html) return {text: '', lines: 0};
  const range = document.createRange(); range.selectNodeContents(html);
  const tops = new Set([...range.getClientRects()].filter(r => r.width > 0).map(r => Math.round(r.top)));
  return {text: html.textContent, lines: tops.size, width: html.getBoundingClientRect().width};
})"""

# Each of the live view's mode buttons: its label and whether the label fits (no ellipsis).
JS_MODE_BUTTONS = """() => [...document.querySelectorAll('.efis-live .widget-toggle-button')].map(b => (
  {text: b.textContent.trim(), scroll: b.scrollWidth, client: b.clientWidth}))"""


# Bounding boxes (viewport coordinates) of the first element matching each selector, after scrolling the
# widget to the top of the notebook's scrolled area.
JS_RECTS = """([box, sels]) => {
  const w = document.querySelector(box);
  if (!w) return null;
  w.scrollIntoView({block: 'start'});
  const out = {viewport: [window.innerWidth, window.innerHeight]};
  for (const s of sels) {
    const e = w.querySelector(s);
    if (!e) { out[s] = null; continue; }
    const r = e.getBoundingClientRect();
    out[s] = {left: r.left, top: r.top, right: r.right, bottom: r.bottom, width: r.width, height: r.height,
              natural: e.naturalWidth ? [e.naturalWidth, e.naturalHeight] : null};
  }
  return out;
}"""

# Every output of the notebook, as the front end holds it (the kernel's full mime bundle).
JS_OUTPUTS = """() => {
  const cells = window.jupyterapp.shell.currentWidget.content.model.cells;
  const out = [];
  for (let i = 0; i < cells.length; i++) {
    const c = cells.get(i);
    if (c.type !== 'code') continue;
    for (let j = 0; j < c.outputs.length; j++) out.push({cell: i, output: c.outputs.get(j).toJSON()});
  }
  return out;
}"""

JS_NOTEBOOK = "() => window.jupyterapp.shell.currentWidget.content.model.toJSON()"

# Watch the live view from the next Enter key press: when its info says "computing", when it stops saying
# so (the kernel sent the new mesh, then the new info), and k3d's first draw call after "computing" (k3d
# draws on demand: the first draw after the request is the new mesh's). performance.now() times.
JS_WATCH_LIVE = """(mark) => {
  const canvas = document.querySelector(`[data-efis-canvas="${mark}"]`);
  const gl = canvas.getContext('webgl2');
  if (gl && !gl.__efisLiveWrapped) {
    gl.__efisLiveWrapped = true;
    for (const fn of ['drawElements', 'drawArrays', 'drawElementsInstanced', 'drawArraysInstanced']) {
      const orig = gl[fn].bind(gl);
      gl[fn] = (...args) => { const w = window.__efisLive;
        if (w && w.tcomputing !== null && w.tdraw === null) w.tdraw = performance.now(); return orig(...args); };
    }
  }
  const box = document.querySelector('.efis-live');
  const w = window.__efisLive = {t0: null, tcomputing: null, tdone: null, tdraw: null, texts: []};
  const info = () => box.querySelector('.widget-html-content') || box;
  const check = () => {
    if (w.t0 === null) return;
    const busy = box.classList.contains('efis-computing') || /computing/.test(info().textContent);
    if (busy && w.tcomputing === null) w.tcomputing = performance.now();
    if (!busy && w.tcomputing !== null && w.tdone === null) { w.tdone = performance.now(); w.texts.push(info().textContent); }
  };
  new MutationObserver(check).observe(box, {subtree: true, childList: true, characterData: true, attributes: true});
  const onKey = (e) => { if (e.key === 'Enter' && w.t0 === null) w.t0 = performance.now(); };
  document.addEventListener('keydown', onKey, true);
  return true;
}"""


def _set_slider(page, box_selector: str, value: float) -> None:
    """Type a value into an ipywidgets slider's readout and press Enter (what a user can do too)."""
    readout = page.locator(f"{box_selector} .widget-readout").first
    readout.click()
    readout.fill(f"{value:.3f}")
    readout.press("Enter")


def _key_slider(page, box_selector: str, key: str, times: int = 1) -> str:
    """Press ``key`` on the handle of a widget's (selection) slider ``times`` times, as a keyboard user
    does (Home, End, arrows); returns the slider's readout after it."""
    handle = page.locator(f"{box_selector} .noUi-handle").first
    for _ in range(times):
        handle.press(key)
    return page.locator(f"{box_selector} .widget-readout").first.text_content().strip()


def _shot(page, mark: str) -> np.ndarray:
    return _png(page.locator(f'[data-efis-canvas="{mark}"]').screenshot())


def _settle(page, mark: str, timeout: float = 20.0) -> np.ndarray:
    """A screenshot once two consecutive ones agree (the picture stopped changing)."""
    prev = _shot(page, mark)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        page.wait_for_timeout(300)
        cur = _shot(page, mark)
        if _diff(prev, cur) < 0.05:
            return cur
        prev = cur
    return prev


def _run_notebook(page, lab_log: Path) -> float:
    page.wait_for_function(f"() => {{ const s = ({JS_STATE})(); return s.ready && s.status === 'idle'; }}",
                           timeout=120_000)
    start = time.monotonic()
    page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
    deadline = start + RUN_ALL_TIMEOUT_S
    idle_done = 0
    while time.monotonic() < deadline:
        state = page.evaluate(JS_STATE)
        if state["errors"]:
            pytest.fail("the notebook raised in the browser:\n" + "\n".join(state["errors"]))
        idle_done = idle_done + 1 if (state["done"] == state["n"] and state["status"] == "idle") else 0
        if idle_done >= 2:
            return time.monotonic() - start
        page.wait_for_timeout(1000)
    pytest.fail(f"Run All did not finish within {RUN_ALL_TIMEOUT_S} s: {page.evaluate(JS_STATE)}\n{_tail(lab_log)}")


def _inside(rect, viewport) -> bool:
    return (rect is not None and rect["left"] >= 0 and rect["top"] >= 0 and rect["right"] <= viewport[0] + 0.5
            and rect["bottom"] <= viewport[1] + 0.5 and rect["width"] > 0 and rect["height"] > 0)


def _check_fits(page, box: str, picture: str, slider: str) -> dict:
    """Picture and slider of a widget both inside the viewport at once, the slider above the picture."""
    rects = page.evaluate(JS_RECTS, [box, [picture, slider]])
    assert rects is not None, f"no {box} in the page"
    vp, pic, sl = rects["viewport"], rects[picture], rects[slider]
    assert vp == [VIEWPORT["width"], VIEWPORT["height"]], vp
    assert _inside(pic, vp) and _inside(sl, vp), f"{box}: picture {pic} or slider {sl} outside the {vp} viewport"
    assert sl["bottom"] <= pic["top"] + 1 or sl["top"] >= pic["bottom"] - 1, f"{box}: slider overlaps the picture"
    return rects


def _static_html(nb_json: dict, tmp: Path) -> tuple[str, Path]:
    """The notebook as a reader without a kernel sees it: widget views stripped by the executor, then HTML."""
    import importlib.util

    import nbformat
    from nbconvert import HTMLExporter

    spec = importlib.util.spec_from_file_location("run_notebooks", REPO / "notebooks" / "run_notebooks.py")
    executor = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(executor)
    for cell in nb_json["cells"]:                  # the front end's model writes unset fields as null
        for key in [k for k, v in cell.items() if v is None]:
            del cell[key]
    nb = nbformat.from_dict(nb_json)
    executor.strip_widget_state(nb)
    html, _ = HTMLExporter().from_notebook_node(nb)
    path = tmp / "static.html"
    path.write_text(html)
    return html, path


#: The sections of notebook 02 left out of the browser's copy: the ablations (Figs. 23-25) draw static figures
#: only, no widget, and nbval runs them in the same ``make test``; they would add about 30 s here.
ABLATION_SECTIONS = ("## 6 · ", "## 7 · ", "## 8 · ")


def _without_ablations(cells):
    """The cells of the notebook but those of :data:`ABLATION_SECTIONS` (each up to the next ``## `` heading)."""
    kept, skipping, dropped = [], False, 0
    for cell in cells:
        src = cell.source if isinstance(cell.source, str) else "".join(cell.source)
        if cell.cell_type == "markdown" and src.startswith("## "):
            skipping = src.startswith(ABLATION_SECTIONS)
            dropped += skipping
        if not skipping:
            kept.append(cell)
    assert dropped == len(ABLATION_SECTIONS), f"expected the sections {ABLATION_SECTIONS} in {NOTEBOOK.name}"
    return kept


def test_notebook_02_in_a_real_browser(tmp_path, capsys, record_property):
    _requirements()
    import nbformat
    from playwright.sync_api import sync_playwright

    root = tmp_path / "root"
    root.mkdir()
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for cell in nb.cells:                          # a clean copy: the repository's file is never touched
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nb.cells = _without_ablations(nb.cells)
    nb.cells.append(nbformat.v4.new_code_cell(EXTRA_CELL))
    nbformat.write(nb, root / NOTEBOOK.name)

    port, token = _free_port(), secrets.token_hex(16)
    lab = chromium = None
    page_errors: list[str] = []
    console_errors: list[str] = []
    report = {}
    try:
        lab = _start_lab(tmp_path, root, port, token)
        _wait_lab(lab, port, token, tmp_path / "lab.log")
        chromium, cdp_port = _start_chromium(tmp_path)
        with sync_playwright() as pw:
            browser = pw.chromium.connect_over_cdp(f"http://127.0.0.1:{cdp_port}")
            try:
                page = browser.contexts[0].new_page()
                page.set_viewport_size(VIEWPORT)
                page.set_default_timeout(60_000)
                page.on("pageerror", lambda e: page_errors.append(str(e)))
                page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
                page.goto(f"http://127.0.0.1:{port}/lab/tree/{NOTEBOOK.name}?token={token}")
                run_s = _run_notebook(page, tmp_path / "lab.log")

                # --- the training bars' text stays on one line (1280 px, the file browser open)
                bars = [b for b in page.evaluate(JS_PROGRESS_LINES) if "loss=" in b["text"]]
                assert bars, f"no training progress bar in the page: {page.evaluate(JS_PROGRESS_LINES)}"
                assert all(b["lines"] == 1 for b in bars), f"a progress bar's text wraps: {[b for b in bars if b['lines'] != 1]}"
                report["bars"] = (f"{len(bars)} training bars, each on one line, the longest text "
                                  f"{max(len(b['text']) for b in bars)} characters")

                # --- item 2: every widget output carries a picture and one line; so does the static notebook
                outputs = page.evaluate(JS_OUTPUTS)
                ours = [o for o in outputs if o["output"].get("data", {}).get("text/plain") == STATIC_LINE]
                assert len(ours) >= 4, (f"expected 4 widget outputs of the package with the line {STATIC_LINE!r} "
                                        f"(two 3D scrubbers, the live view, the 2D scrubber), got {len(ours)}")
                assert all("image/png" in o["output"]["data"] for o in ours), "a widget output without a PNG poster"
                html, static_path = _static_html(page.evaluate(JS_NOTEBOOK), tmp_path)
                assert "object at 0x" not in html and "application/vnd.jupyter.widget-view" not in html
                # nbconvert shows each widget's PNG (it ranks image/png above the text line)
                for o in ours:
                    assert o["output"]["data"]["image/png"][:200] in html, f"cell {o['cell']}: no picture in the HTML"
                static = page.context.new_page()
                static.set_viewport_size(VIEWPORT)
                static.goto(static_path.as_uri())
                static.locator("img").nth(0).wait_for()
                _save(tmp_path, {"static_notebook": _png(static.screenshot(full_page=True))})
                static.close()

                # --- item 1: the 2D scrubber's picture, at its rendered size, and its slider fit the screen
                page.wait_for_selector(".efis-scrubber-2d img", state="attached")
                rects = _check_fits(page, ".efis-scrubber-2d", "img", ".widget-hslider")
                img = rects["img"]
                assert img["natural"] and abs(img["width"] - img["natural"][0]) <= 1, \
                    f"the 2D scrubber's picture is stretched: {img['natural']} px shown at {img['width']:.0f} px"
                assert rects[".widget-hslider"]["bottom"] <= img["top"] + 1, "the slider must sit above the picture"
                _save(tmp_path, {"scrubber_2d": _png(page.screenshot())})
                report["2d"] = f"{img['natural'][0]}x{img['natural'][1]} px picture shown at " \
                               f"{img['width']:.0f}x{img['height']:.0f}, slider {rects['.widget-hslider']['width']:.0f} px wide"

                # --- the 3D scrubber: it fits, draws a shape, and the slider changes it without the kernel
                page.wait_for_selector(".efis-scrubber canvas", state="attached")
                _check_fits(page, ".efis-scrubber", "canvas", ".widget-hslider")
                _save(tmp_path, {"scrubber_3d_screen": _png(page.screenshot())})
                assert page.evaluate(JS_MARK_CANVAS, [".efis-scrubber", "scrub"]) > 10_000
                s0 = _settle(page, "scrub")
                blue0 = _morph_pixels(s0).mean()
                assert s0.std() > 5 and blue0 > 0.01, \
                    f"the k3d canvas looks blank at t = 0 (pixel std {s0.std():.1f}, morph pixels {blue0:.3%})"
                latencies, draws = [], []
                shots = {0.0: s0}
                last = round(float(page.locator(".efis-scrubber .noUi-handle").first.get_attribute("aria-valuemax")))
                for t, key, times in ((1.0, "End", 1), (0.0, "Home", 1), (1.0, "End", 1),
                                      (0.5, "ArrowLeft", last - last // 2)):
                    page.evaluate(JS_WATCH, "scrub")
                    readout = _key_slider(page, ".efis-scrubber", key, times)
                    if t in (0.0, 1.0):
                        assert readout == f"{t:.3f}", f"the scrubber's readout shows {readout!r} at t = {t}"
                    page.wait_for_function("() => window.__efisWatch.t1 !== null", timeout=30_000)
                    w = page.evaluate("window.__efisWatch")
                    latencies.append(w["t1"] - w["t0"])
                    if w["tdraw"] is not None:
                        draws.append(w["tdraw"] - w["t0"])
                    shots[t] = _settle(page, "scrub")
                s1 = shots[1.0]
                _save(tmp_path, {"scrub_t0": s0, "scrub_t1": s1, "scrub_t05": shots[0.5]})
                assert _morph_pixels(s1).mean() > 0.01, "the k3d canvas looks blank at t = 1"
                change = _changed_share(s0, s1)
                assert change > 0.2, (f"moving the slider from 0 to 1 did not change the picture ({change:.1%} of "
                                      "the shape's pixels changed)")
                # --- item 8: what the package controls, slider event -> k3d draw call, bounded
                assert len(draws) == len(latencies), f"no k3d draw call seen after some moves: {draws}"
                assert statistics.median(draws) < DRAW_CALL_BOUND_MS, \
                    f"slider Enter -> k3d draw call took {draws} ms (bound {DRAW_CALL_BOUND_MS} ms)"

                # --- Play runs in the browser: with the kernel asleep, Play moves t and the picture
                assert _key_slider(page, ".efis-scrubber", "Home") == "0.000"
                _settle(page, "scrub")
                page.evaluate(JS_SLEEP_KERNEL, 20)
                page.wait_for_function(f"() => ({JS_KERNEL_STATUS})() === 'busy'", timeout=30_000)
                page.evaluate(JS_WATCH_PLAY, "scrub")
                page.locator(".efis-scrubber .widget-play button").first.click()
                page.wait_for_function("() => window.__efisPlay.done", timeout=60_000)
                played = page.evaluate("window.__efisPlay")
                assert played["kernel"] == "busy", \
                    f"Play moved the scrubber only once the kernel was {played['kernel']!r}: {played}"
                report["play"] = (f"with the kernel asleep, Play moved t from {played['r0']} to {played['readout']} "
                                  f"and changed {played['changed']} of 128x128 pixels")
                page.wait_for_function(f"() => ({JS_KERNEL_STATUS})() === 'idle'", timeout=120_000)
                _save(tmp_path, {"scrub_played": _settle(page, "scrub")})

                # --- item 3: the live view agrees with itself
                page.wait_for_selector(".efis-live canvas", state="attached")
                buttons = page.evaluate(JS_MODE_BUTTONS)
                assert [b["text"] for b in buttons] == ["forw", "backw", "meanw"], buttons
                assert all(b["scroll"] <= b["client"] for b in buttons), f"a mode button's label is cut: {buttons}"
                report["modes"] = ", ".join(f"{b['text']} {b['scroll']}/{b['client']} px" for b in buttons)
                _check_fits(page, ".efis-live", "canvas", ".widget-hslider")
                readout = page.locator(".efis-live .widget-readout").first.text_content().strip()
                assert readout == "0.250", f"after live.update(0.25) the live view's slider reads {readout!r}"
                assert page.evaluate(JS_MARK_CANVAS, [".efis-live", "live"]) > 10_000
                live, per_move = {}, []
                for t in (1.0, 0.0, 1.0):
                    page.evaluate(JS_WATCH_LIVE, "live")
                    _set_slider(page, ".efis-live", t)
                    page.wait_for_function("() => window.__efisLive.tdone !== null", timeout=60_000)
                    page.wait_for_function("() => window.__efisLive.tdraw !== null", timeout=30_000)
                    w = page.evaluate("window.__efisLive")
                    assert w["tdraw"] <= w["tdone"] + 5000, f"no k3d draw call for the new mesh: {w}"
                    assert w["tcomputing"] is not None and w["tcomputing"] <= w["tdone"], w
                    assert f"t = {t:.3f}" in w["texts"][-1], f"the live view ended at {w['texts'][-1]!r}, not t = {t}"
                    per_move.append({"computing_ms": w["tcomputing"] - w["t0"], "mesh_ms": w["tdone"] - w["t0"],
                                     "drawn_ms": w["tdraw"] - w["t0"]})
                    live[t] = _settle(page, "live")
                # same camera and size as the scrubber: the live picture at t must match the scrubber's at
                # t far better than the scrubber's pictures at 0 and 1 match each other (a stale or
                # streaky mesh, old vertices with new indices, would not)
                _save(tmp_path, {"live_t0": live[0.0], "live_t1": live[1.0]})
                err1, err0 = _changed_share(live[1.0], s1), _changed_share(live[0.0], s0)
                assert max(err0, err1) < 0.5 * change, \
                    (f"the live view does not show the mesh of its t: {err1:.1%} (t = 1) and {err0:.1%} (t = 0) of "
                     f"the pixels differ from the scrubber's picture, against {change:.1%} between t = 0 and 1")
                # a burst of 20 moves: stale requests are dropped, the view ends on the last one. The moves are
                # typed into the readout 20 ms apart inside the page, as a quick drag makes them (typed one by
                # one through Playwright on a loaded machine they came 0.67 s apart, slower than a mesh is made,
                # and then none is stale); ipywidgets may merge moves made while the kernel has not yet
                # answered the previous one, so the kernel gets some of the 20, never fewer than two here
                burst = [round(0.045 * k, 3) for k in range(1, 21)]          # 0.045 ... 0.9: ends off the last t
                start = time.monotonic()
                page.evaluate(JS_TYPE_BURST, [".efis-live", [f"{t:.3f}" for t in burst], 20])
                typed_s = time.monotonic() - start
                # done: moves of the burst arrived (the view counts them), none is computing, the last is shown
                page.wait_for_function(
                    "() => { const b = document.querySelector('.efis-live');"
                    " const m = b.textContent.match(/(\\d+) of (\\d+) slider requests computed/);"
                    f" return !b.classList.contains('efis-computing') && m !== null && +m[2] >= 5 &&"
                    f" b.textContent.includes('t = {burst[-1]:.3f},'); }}",
                    timeout=60_000)
                settled_s = time.monotonic() - start
                text = page.locator(".efis-live").first.text_content()
                m = re.search(r"(\d+) of (\d+) slider requests computed \((\d+) stale ones dropped\)", text)
                assert m, f"the live view does not count its requests: {text!r}"
                computed, requests, dropped = (int(g) for g in m.groups())
                assert requests >= 3 + 2 and dropped > 0 and computed + dropped == requests, \
                    f"{m.group(0)}; the 20 moves were typed in {typed_s:.1f} s, the last mesh shown after {settled_s:.1f} s"
                report["burst"] = (f"20 moves typed in {typed_s:.1f} s, last mesh shown {settled_s:.1f} s after the "
                                   f"first; {m.group(0)}")
            finally:
                browser.close()
        assert not page_errors, f"page errors: {page_errors}"
        record_property("scrub_latency_ms", latencies)
        record_property("scrub_draw_call_ms", draws)
        record_property("live_move_ms", per_move)
        composite = [x - d for x, d in zip(latencies, draws)]
        with capsys.disabled():
            print(f"\n[browser] Run All {run_s:.0f} s (EFIS_PRESET=ci), viewport {VIEWPORT['width']}x{VIEWPORT['height']}; "
                  f"2D scrubber: {report['2d']}\n"
                  f"[browser] scrub, slider Enter -> k3d draw call (asserted median < {DRAW_CALL_BOUND_MS} ms): "
                  f"{', '.join(f'{x:.0f}' for x in draws)} ms; software-WebGL compositing after it (not bounded): "
                  f"{', '.join(f'{x:.0f}' for x in composite)} ms; pixels changed 0 -> 1: {change:.0%}\n"
                  f"[browser] {report['play']}; live view's mode buttons (label / button width): {report['modes']}; "
                  f"{report['bars']}\n"
                  f"[browser] live view at its default resolution, per move (Enter -> 'computing' / mesh sent / drawn): "
                  + "; ".join(f"{m['computing_ms']:.0f} / {m['mesh_ms']:.0f} / {m['drawn_ms']:.0f} ms" for m in per_move)
                  + f" (target <= 500 ms; reported, not asserted); live vs scrubber: {err0:.0%} (t = 0), "
                  f"{err1:.0%} (t = 1); {report['burst']}; console errors: {len(console_errors)}")
    finally:
        _stop(chromium, "chromium")
        _stop(lab, "JupyterLab")
