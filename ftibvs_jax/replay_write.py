"""Writing a replay: GIF frames streamed through Pillow (no system tool), MP4 through
matplotlib's FFMpegWriter (needs ffmpeg), atomically (a partial file with a unique hidden
name, ``.NAME.XXXXXXXX.partial.gif``, is moved into place; no other file is touched)."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from .replay import SUFFIXES
from .study.files import replacing
from .study.progress import Progress

# --------------------------------------------------------------------------- writers

def _gif_writer_cls():
    from matplotlib.animation import AbstractMovieWriter

    class _GifStream(AbstractMovieWriter):
        """Streams an animated GIF through Pillow, one frame at a time.

        matplotlib's PillowWriter keeps every frame in memory until ``finish`` (2000
        frames of 960 x 400 RGB are 2.3 GB); this writer writes each grabbed frame at
        once: the rectangle that changed since the previous frame, quantised to its own
        colour table, with the unchanged pixels in it transparent (disposal 1: leave the
        previous frame in place). It grabs the canvas as drawn (by blitting), without
        redrawing the figure.
        """

        def setup(self, fig, outfile, dpi=None):
            super().setup(fig, outfile, dpi=dpi)
            w, h = fig.canvas.get_width_height()
            self._size = (w, h)
            self._fh = open(outfile, "wb")
            # GIF89a header, logical screen without global colour table, loop forever.
            self._fh.write(b"GIF89a" + _u16(w) + _u16(h) + b"\x00\x00\x00")
            self._fh.write(b"!\xff\x0bNETSCAPE2.0\x03\x01" + _u16(0) + b"\x00")
            self._prev = None
            self._n = 0

        def grab_frame(self, **savefig_kwargs):
            from PIL import GifImagePlugin, Image
            buf = np.asarray(self.fig.canvas.buffer_rgba())
            if (buf.shape[1], buf.shape[0]) != self._size:
                raise RuntimeError(f"frame size changed from {self._size} to {buf.shape[1::-1]}")
            # one uint32 per pixel (bytes R, G, B, A): compares and packs colours in one op
            cur = np.ascontiguousarray(buf).view("<u4")[..., 0] & 0xFFFFFF   # a copy: the canvas is reused
            changed = np.ones(cur.shape, bool) if self._prev is None else cur != self._prev
            self._prev = cur
            rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
            if rows.size:
                y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            else:
                y0, y1, x0, x1 = 0, 1, 0, 1
            # Only the changed pixels are coded; the others get a transparent index (disposal
            # 1 leaves the previous frame under them): long runs that LZW stores almost free.
            box = changed[y0:y1, x0:x1]
            uniq, inv, counts = np.unique(cur[y0:y1, x0:x1][box], return_inverse=True, return_counts=True)
            rgb = np.stack([uniq & 255, (uniq >> 8) & 255, (uniq >> 16) & 255], 1).astype(np.int32)
            if len(uniq) <= 255:          # exact colours (the usual case for plots)
                colors, codes = rgb, inv.ravel()
            else:                         # the 255 most frequent colours, exact; the rest to the nearest
                top = np.argsort(-counts, kind="stable")[:255]
                colors = rgb[top]
                a, c = rgb.astype(np.float32), colors.astype(np.float32)
                lut = np.argmin((c * c).sum(1)[None, :] - 2.0 * (a @ c.T), axis=1)   # nearest, |a|^2 dropped
                codes = lut[inv.ravel()]
            ncol = len(colors)
            clear = ncol
            table = 2 ** max(1, math.ceil(math.log2(ncol + 1)))
            pal = colors.ravel().tolist() + [0] * (3 * (table - ncol))
            idx = np.full(box.shape, clear, np.uint8)
            idx[box] = codes
            part = Image.frombytes("P", (int(x1 - x0), int(y1 - y0)), idx.tobytes())
            part.putpalette(pal)
            # GIF delays are whole 1/100 s: spread the rounding so the mean rate is fps.
            cs = round(100 * (self._n + 1) / self.fps) - round(100 * self._n / self.fps)
            self._n += 1
            for chunk in GifImagePlugin.getdata(part, offset=(int(x0), int(y0)), duration=10 * max(cs, 1),
                                                disposal=1, transparency=clear, include_color_table=True):
                self._fh.write(chunk)

        def finish(self):
            if getattr(self, "_fh", None) is not None:
                self._fh.write(b";")
                self._fh.close()
                self._fh = None
                self._prev = None

    return _GifStream


def _u16(v: int) -> bytes:
    return int(v).to_bytes(2, "little")


def _ffmpeg_writer_cls():
    from matplotlib.animation import FFMpegWriter

    class _FFMpegStream(FFMpegWriter):
        """matplotlib's FFMpegWriter fed the blitted canvas (no full redraw per frame)."""

        def grab_frame(self, **savefig_kwargs):
            self._proc.stdin.write(bytes(self.fig.canvas.buffer_rgba()))

    return _FFMpegStream


def check_out(out) -> Path:
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"--out must end in .gif or .mp4, got {str(out)!r}")
    if suffix == ".mp4":
        import matplotlib
        exe = matplotlib.rcParams["animation.ffmpeg_path"]
        if shutil.which(exe) is None:
            raise RuntimeError(f"writing {out.name} needs ffmpeg, which was not found on the PATH "
                               f"(animation.ffmpeg_path = {exe!r}); install ffmpeg or write a .gif instead "
                               "(GIFs need no system tool)")
    return out


def write(movie, out: Path, fps, progress: bool) -> int:
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        if fps > 50:
            raise ValueError(f"GIF delays are whole 1/100 s and viewers slow down frames shorter than "
                             f"0.02 s: use fps <= 50 for a GIF (got {fps}); raise speed instead")
        writer = _gif_writer_cls()(fps=fps)
    else:
        writer = _ffmpeg_writer_cls()(fps=fps)
    n = movie.n_frames
    bar = Progress(n, out.name, "frames", enabled=progress, every=2.0)
    # ffmpeg picks the format by the suffix: the temporary name ends in .partial.gif / .mp4
    with replacing(out, ".partial" + out.suffix) as tmp, writer.saving(movie.fig, str(tmp), movie.fig.dpi):
        # the background is drawn by the first render, after setup (the mp4 writer may
        # round the figure size to even pixels)
        for j in range(n):
            movie.render(j)
            writer.grab_frame()
            bar.update(1)
    bar.close()
    return n
