"""A static picture in every widget's output, for readers without a kernel.

A widget's output holds its view (``application/vnd.jupyter.widget-view+json``), which only a live
kernel can draw, and a ``text/plain`` repr, which is all that GitHub, nbconvert or a closed notebook show
(for a k3d plot: ``Scrubber(children=(<k3d.plot.Plot object at 0x...>, ...``). The widgets of the package
add a PNG poster of their current frame and one plain line instead of that repr; a notebook front end
with the widget manager still draws the live widget (it ranks the widget view first), and the others
show the picture.
"""
from __future__ import annotations

import base64
import io

#: The ``text/plain`` of every widget of the package.
STATIC_LINE = "live widget: run the notebook to scrub"


def figure_png(fig, dpi: int = 100, *, close: bool = True) -> bytes:
    """PNG bytes of a matplotlib figure, in 256 colours (closed afterwards unless ``close=False``).

    A palette of 256 colours looks the same on these pictures (smooth colour maps, shaded meshes) and
    makes the file about 10x smaller than matplotlib's RGBA PNG (480 x 480 px: 27 kB against 258 kB),
    which is what a widget's frames cost to send and a committed poster to store.
    """
    import matplotlib.pyplot as plt
    from PIL import Image

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        if close:
            plt.close(fig)
    image = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    out = io.BytesIO()
    image.quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(out, format="png")
    return out.getvalue()


class StaticFallback:
    """Mixin for ipywidgets: adds ``image/png`` (from ``self.poster()``) and :data:`STATIC_LINE`.

    ``poster()`` returns PNG bytes of what the widget shows now, or None (then only the line is added).
    """

    def poster(self) -> bytes | None:  # pragma: no cover - every subclass defines it
        return None

    def _repr_mimebundle_(self, **kwargs):
        data = super()._repr_mimebundle_(**kwargs) or {}
        data["text/plain"] = STATIC_LINE
        png = self.poster()
        if png:
            data["image/png"] = base64.b64encode(png).decode("ascii")
        return data
