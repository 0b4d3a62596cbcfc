"""Allan deviation plot of a calibration run, in the style of the paper's Figs. 3 and 5.

One panel per axis; every sensor's overlapping Allan deviation (dots) with its 95% χ² band
(shaded) and its fitted IEEE Std 952 model (line), on log-log axes. Gyro in °/h on the top row,
accelerometer in m/s² on the bottom row. Drawn with Pillow (2x supersampled, then box-averaged:
anti-aliased lines at a fraction of a plotting library's start-up cost), written atomically.
"""

from __future__ import annotations

import importlib.util
import math
from functools import cache
from pathlib import Path

import numpy as np

from virtual_gyro.atomic import atomic_path
from virtual_gyro.core.chi2 import chi2_interval
from virtual_gyro.core.units import from_si

#: matplotlib's tab10 / tab20 colour cycles
_TAB10 = ('1f77b4', 'ff7f0e', '2ca02c', 'd62728', '9467bd', '8c564b', 'e377c2', '7f7f7f', 'bcbd22', '17becf')
_TAB20 = ('1f77b4', 'aec7e8', 'ff7f0e', 'ffbb78', '2ca02c', '98df8a', 'd62728', 'ff9896', '9467bd', 'c5b0d5',
          '8c564b', 'c49c94', 'e377c2', 'f7b6d2', '7f7f7f', 'c7c7c7', 'bcbd22', 'dbdb8d', '17becf', '9edae5')
_SS = 2                      # supersampling factor
_W, _ROW_H = 1650, 506       # output size (px): width, height of one panel row
_TOP, _BOTTOM, _LEFT, _RIGHT, _GAP_X, _GAP_Y = 92, 62, 92, 14, 74, 40
_SUP = str.maketrans('-0123456789', '⁻⁰¹²³⁴⁵⁶⁷⁸⁹')


@cache
def _font(size: int):
    from PIL import ImageFont

    spec = importlib.util.find_spec('matplotlib')  # its DejaVu Sans, without importing it
    if spec is not None and spec.origin:
        ttf = Path(spec.origin).parent / 'mpl-data' / 'fonts' / 'ttf' / 'DejaVuSans.ttf'
        if ttf.exists():
            return ImageFont.truetype(str(ttf), size)
    return ImageFont.load_default(size)


def preload() -> None:
    """Import Pillow and load the fonts (e.g. in a thread while the data is read)."""
    from PIL import Image, ImageDraw  # noqa: F401

    for size in (11, 12, 13):
        _font(size * _SS)


def _rgb(hexcode: str, alpha: int | None = None) -> tuple[int, ...]:
    c = tuple(int(hexcode[i:i + 2], 16) for i in (0, 2, 4))
    return c if alpha is None else (*c, alpha)


class _Panel:
    """Log-log data → pixel mapping of one panel (supersampled pixels)."""

    def __init__(self, box: tuple[int, int, int, int], xlim: tuple[float, float], ylim: tuple[float, float]):
        self.box = box
        self.lx = (math.log10(xlim[0]), math.log10(xlim[1]))
        self.ly = (math.log10(ylim[0]), math.log10(ylim[1]))

    def xy(self, x: np.ndarray, y: np.ndarray) -> list[tuple[float, float]]:
        x0, y0, x1, y1 = self.box
        lx = (np.log10(x) - self.lx[0]) / (self.lx[1] - self.lx[0])
        with np.errstate(divide='ignore', invalid='ignore'):
            ly = np.log10(np.maximum(y, 1e-300))
        ly = np.clip((ly - self.ly[0]) / (self.ly[1] - self.ly[0]), -0.002, 1.002)
        px = x0 + lx * (x1 - x0)
        py = y1 - ly * (y1 - y0)
        return list(zip(px.tolist(), py.tolist(), strict=True))


def _decades(lo: float, hi: float) -> list[int]:
    return list(range(math.ceil(math.log10(lo) - 1e-9), math.floor(math.log10(hi) + 1e-9) + 1))


def plot_allan(cr, path: str | Path, accel: bool = True) -> None:
    """Write the plot (PNG) of a :class:`~virtual_gyro.tools.calibrate.CalibrationRun`."""
    from PIL import Image, ImageDraw

    rows = 2 if accel else 1
    s = _SS
    w, h = _W * s, (_TOP + _BOTTOM + rows * _ROW_H) * s
    img = Image.new('RGB', (w, h), 'white')
    draw = ImageDraw.Draw(img, 'RGBA')  # RGBA fills blend: translucent bands
    f_leg, f_tick, f_lab = (_font(k * s) for k in (11, 12, 13))
    pal = _TAB20 if len(cr.sensors) > 10 else _TAB10
    kinds = ((lambda r: r.gyro_fits, lambda x: from_si(x, 'deg_per_h'), '°/h', 'gyro'),
             (lambda r: r.accel_fits, lambda x: x, 'm/s²', 'accel'))[:rows]
    pw = (_W - _LEFT - _RIGHT - 2 * _GAP_X) / 3
    # every fit's 95% χ² band in one call (the quantile iteration is vectorized)
    fits = [f for get, *_ in kinds for r in cr.sensors for f in get(r)]
    ci = chi2_interval(np.concatenate([f.avar for f in fits]), np.concatenate([f.edf for f in fits]))
    cuts = np.cumsum([len(f.avar) for f in fits])[:-1]
    bands = {id(f): c for f, c in zip(fits, np.split(ci, cuts), strict=True)}
    for row, (get, conv, unit, what) in enumerate(kinds):
        for a in range(3):
            x0 = (_LEFT + a * (pw + _GAP_X)) * s
            y0 = (_TOP + row * _ROW_H) * s
            box = (round(x0), y0, round(x0 + pw * s), y0 + (_ROW_H - _GAP_Y) * s)
            curves = []
            for i, r in enumerate(cr.sensors):
                f = get(r)[a]
                adev = conv(np.sqrt(f.avar))
                curves.append((i, f.tau, adev, conv(np.sqrt(bands[id(f)])),
                               conv(np.sqrt(np.maximum(f.model(f.tau), 1e-300)))))
            taus = np.concatenate([c[1] for c in curves])
            devs = np.concatenate([c[2] for c in curves])
            pos = devs[devs > 0]
            ylim = (pos.min() / 3.0, pos.max() * 3.0) if pos.size else (1e-6, 1.0)
            xlim = (taus.min() / 1.25, taus.max() * 1.25)
            p = _Panel(box, xlim, ylim)
            _axes(draw, p, xlim, ylim, f_tick, s, bottom=row == rows - 1)
            for i, tau, _adev, band, _model in curves:
                col = pal[i % len(pal)]
                draw.polygon(p.xy(tau, band[:, 0]) + p.xy(tau[::-1], band[::-1, 1]), fill=_rgb(col, 38))
            for i, tau, adev, _band, model in curves:
                col = _rgb(pal[i % len(pal)])
                draw.line(p.xy(tau, model), fill=col, width=2 * s, joint='curve')
                rr = 1.6 * s
                for x, y in p.xy(tau, adev):
                    draw.ellipse((x - rr, y - rr, x + rr, y + rr), fill=col)
            draw.rectangle(box, outline='black', width=s)
            draw.text((box[2] - 8 * s, box[1] + 6 * s), f'{what} {"xyz"[a]}', fill='black', font=f_lab,
                      anchor='ra')
            if a == 0:
                _vtext(img, f'Allan deviation [{unit}]', f_lab, (box[0] - 62 * s, (box[1] + box[3]) // 2))
            if row == rows - 1:
                draw.text(((box[0] + box[2]) / 2, box[3] + 24 * s), 'τ [s]', fill='black', font=f_lab,
                          anchor='ma')
    _legend(draw, [r.calibration.name for r in cr.sensors], pal, f_leg, w, s)
    draw.text((w / 2, 8 * s), 'overlapping Allan deviation (dots, 95% χ² band) and the fitted IEEE Std 952 '
              'model (lines)', fill='black', font=f_lab, anchor='ma')
    out = img.reduce(s)  # s×s box average: the anti-aliasing
    with atomic_path(path) as tmp:
        out.save(tmp, format='PNG', compress_level=3)


def _axes(draw, p: _Panel, xlim, ylim, font, s: int, bottom: bool) -> None:
    """Decade grid lines and tick labels (10ⁿ) of one panel."""
    x0, y0, x1, y1 = p.box
    grid = (0, 0, 0, 40)
    for k in _decades(*xlim):
        (x, _), = p.xy(np.array([10.0 ** k]), np.array([ylim[0]]))
        draw.line([(x, y0), (x, y1)], fill=grid, width=s)
        draw.line([(x, y1), (x, y1 + 5 * s)], fill='black', width=s)
        if bottom:
            draw.text((x, y1 + 7 * s), f'10{str(k).translate(_SUP)}', fill='black', font=font, anchor='ma')
    ks = _decades(*ylim)
    step = max(1, math.ceil(len(ks) / 8))
    for k in ks[::step]:
        (_, y), = p.xy(np.array([xlim[0]]), np.array([10.0 ** k]))
        draw.line([(x0, y), (x1, y)], fill=grid, width=s)
        draw.line([(x0 - 5 * s, y), (x0, y)], fill='black', width=s)
        draw.text((x0 - 7 * s, y), f'10{str(k).translate(_SUP)}', fill='black', font=font, anchor='rm')


def _vtext(img, text: str, font, center: tuple[float, float]) -> None:
    """Text rotated by 90° (a y-axis label) centred at ``center``."""
    from PIL import Image, ImageDraw

    x0, y0, x1, y1 = font.getbbox(text)
    tile = Image.new('L', (x1 - x0 + 4, y1 - y0 + 4), 0)
    ImageDraw.Draw(tile).text((2 - x0, 2 - y0), text, fill=255, font=font)
    tile = tile.rotate(90, expand=True)
    img.paste((0, 0, 0), (round(center[0] - tile.width / 2), round(center[1] - tile.height / 2)), tile)


def _legend(draw, names: list[str], pal, font, width: int, s: int) -> None:
    """One row (or more) of coloured dots and sensor names, centred under the title."""
    per_row = 8
    for r0 in range(0, len(names), per_row):
        items = names[r0:r0 + per_row]
        sizes = [font.getlength(n) + 34 * s for n in items]
        x = (width - sum(sizes)) / 2
        y = (34 + 20 * (r0 // per_row)) * s
        for k, (n, wd) in enumerate(zip(items, sizes, strict=True)):
            col = _rgb(pal[(r0 + k) % len(pal)])
            draw.ellipse((x, y - 4 * s, x + 8 * s, y + 4 * s), fill=col)
            draw.text((x + 14 * s, y), n, fill='black', font=font, anchor='lm')
            x += wd
