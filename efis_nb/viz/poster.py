"""A static picture in every widget's output, for readers without a kernel.

A widget's output holds its view (``application/vnd.jupyter.widget-view+json``), which only a live
kernel can draw, and a ``text/plain`` repr, which is all that GitHub, nbconvert or a closed notebook show
(for a k3d plot: ``Scrubber(children=(<k3d.plot.Plot object at 0x...>, ...``). The widgets of the package
add a PNG poster of their current frame and one plain line instead of that repr; a notebook front end
with the widget manager still draws the live widget (it ranks the widget view first), and the others
show the picture. The poster shows the motion, not only the frame the slider is on: the scrubbers draw a
contact sheet of their first, middle and last frames (and the current one, framed or marked), with what
the widget overlays (trajectories, landmarks and their targets), and every poster carries
:data:`STATIC_LINE` inside the picture, since GitHub shows the PNG and not the text beside it.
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


def sheet_frames(n: int, current: int) -> list[int]:
    """Frame indices of a widget's contact sheet: the first, the middle and the last of ``n`` frames, and
    the ``current`` one if it is none of them (sorted, without repeats)."""
    if n < 1:
        raise ValueError(f"a contact sheet needs at least one frame, got n={n}")
    return sorted({0, (n - 1) // 2 if n > 2 else n - 1, n - 1, int(current)})


def caption_figure(fig, line: str = STATIC_LINE) -> None:
    """Write ``line`` into a matplotlib figure, under its panels (room is made at the bottom)."""
    height = fig.get_figheight()
    pad = 0.3                                                    # inches of room for the line
    fig.set_figheight(height + pad)
    fig.subplots_adjust(bottom=pad / (height + pad) + 0.02)
    fig.text(0.5, 0.1 * pad / (height + pad), line, ha="center", va="bottom", fontsize=9, style="italic",
             color="0.25")


def caption_png(png: bytes, line: str = STATIC_LINE) -> bytes:
    """PNG bytes with ``line`` written in a white band under the picture (a widget's poster on GitHub,
    where the ``text/plain`` beside the picture is not shown)."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.open(io.BytesIO(png)).convert("RGB")
    band = 24
    out = Image.new("RGB", (image.width, image.height + band), "white")
    out.paste(image, (0, 0))
    draw = ImageDraw.Draw(out)
    font = ImageFont.load_default(size=13)
    width = draw.textlength(line, font=font)
    draw.text((max(2, (image.width - width) / 2), image.height + 4), line, fill=(64, 64, 64), font=font)
    buf = io.BytesIO()
    out.quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(buf, format="png")
    return buf.getvalue()


def png_sheet(pngs: list[bytes], marked: int | None = None, scale: float = 0.5) -> bytes:
    """PNG frames side by side at ``scale`` of their size, frame ``marked`` framed in orange, with
    :data:`STATIC_LINE` under them (the 2D scrubber's poster)."""
    from PIL import Image, ImageDraw

    images = [Image.open(io.BytesIO(p)).convert("RGB") for p in pngs]
    images = [im.resize((max(1, int(im.width * scale)), max(1, int(im.height * scale)))) for im in images]
    gap = 6
    out = Image.new("RGB", (sum(im.width for im in images) + gap * (len(images) + 1),
                            max(im.height for im in images) + 2 * gap), "white")
    x = gap
    draw = ImageDraw.Draw(out)
    for k, im in enumerate(images):
        out.paste(im, (x, gap))
        if k == marked:
            draw.rectangle([x - 3, gap - 3, x + im.width + 2, gap + im.height + 2], outline=(224, 138, 44), width=3)
        x += im.width + gap
    buf = io.BytesIO()
    out.save(buf, format="png")
    return caption_png(buf.getvalue())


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
