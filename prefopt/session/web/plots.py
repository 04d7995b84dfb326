r"""Server-rendered SVG plots of the posterior along each parameter (no JavaScript, no CDN).

Each plot shows, along one parameter with the others held at the
recommendation, the posterior mean of the utility and a band of two standard
deviations, with a marker at the recommended value. The page embeds the SVG
inline, so it works without network access and prints as it shows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from markupsafe import Markup, escape

from prefopt.exceptions import InputDataError

__all__ = ["slice_svg"]

_WIDTH = 260
_HEIGHT = 120
_PAD_LEFT = 8
_PAD_RIGHT = 8
_PAD_TOP = 18
_PAD_BOTTOM = 22


def _fmt(value: float) -> str:
    """A short decimal for an axis label (4 significant digits)."""
    return f"{value:.4g}"


def slice_svg(
    name: str,
    x: Sequence[float],
    mean: Sequence[float],
    std: Sequence[float],
    *,
    at: float | None = None,
    unit: str = "",
) -> Markup:
    r"""An inline SVG of the posterior mean :math:`\pm 2` std along one parameter.

    Args:
        name: The parameter's name (the plot's title).
        x: ``p`` increasing values of the parameter.
        mean: ``p`` posterior means of the utility at ``x``.
        std: ``p`` posterior standard deviations (non-negative) at ``x``.
        at: The recommended value of the parameter, marked by a vertical line.
        unit: The parameter's unit, shown after the axis labels.

    Returns:
        The ``<svg>`` element as safe markup for a Jinja2 template.

    Raises:
        InputDataError: If the three sequences differ in length, have fewer than
            two points, or hold NaN or infinite values.
    """
    p = len(x)
    if len(mean) != p or len(std) != p or p < 2:
        raise InputDataError(
            "x, mean and std must have one common length of at least 2, "
            f"got {len(x)}, {len(mean)} and {len(std)}"
        )
    values = [float(v) for v in (*x, *mean, *std)]
    if not all(math.isfinite(v) for v in values):
        raise InputDataError(f"the slice of {name!r} holds NaN or infinite values")
    lo = [float(m) - 2.0 * float(s) for m, s in zip(mean, std)]
    hi = [float(m) + 2.0 * float(s) for m, s in zip(mean, std)]
    x_min, x_max = float(min(x)), float(max(x))
    y_min, y_max = min(lo), max(hi)
    x_span = (x_max - x_min) or 1.0
    y_span = (y_max - y_min) or 1.0
    plot_w = _WIDTH - _PAD_LEFT - _PAD_RIGHT
    plot_h = _HEIGHT - _PAD_TOP - _PAD_BOTTOM

    def px(v: float) -> float:
        return _PAD_LEFT + (v - x_min) / x_span * plot_w

    def py(v: float) -> float:
        return _PAD_TOP + (y_max - v) / y_span * plot_h

    xs = [float(v) for v in x]
    line = " ".join(f"{px(a):.1f},{py(b):.1f}" for a, b in zip(xs, (float(m) for m in mean)))
    band = " ".join(
        [f"{px(a):.1f},{py(b):.1f}" for a, b in zip(xs, hi)]
        + [f"{px(a):.1f},{py(b):.1f}" for a, b in zip(reversed(xs), reversed(lo))]
    )
    suffix = f" {unit}" if unit else ""
    title_unit = f" ({unit})" if unit else ""
    parts = [
        f'<svg class="slice" role="img" viewBox="0 0 {_WIDTH} {_HEIGHT}" '
        f'width="{_WIDTH}" height="{_HEIGHT}" data-parameter="{escape(name)}">',
        f"<title>posterior utility along {escape(name)}</title>",
        f'<text x="{_PAD_LEFT}" y="12" class="slice-title">'
        f"{escape(name)}{escape(title_unit)}</text>",
        f'<polygon class="band" points="{band}"/>',
        f'<polyline class="mean" fill="none" points="{line}"/>',
        f'<line class="axis" x1="{_PAD_LEFT}" y1="{_HEIGHT - _PAD_BOTTOM}" '
        f'x2="{_WIDTH - _PAD_RIGHT}" y2="{_HEIGHT - _PAD_BOTTOM}"/>',
        f'<text x="{_PAD_LEFT}" y="{_HEIGHT - 6}" class="tick">{escape(_fmt(x_min))}</text>',
        f'<text x="{_WIDTH - _PAD_RIGHT}" y="{_HEIGHT - 6}" class="tick" '
        f'text-anchor="end">{escape(_fmt(x_max))}{escape(suffix)}</text>',
    ]
    if at is not None and math.isfinite(float(at)):
        a = min(max(float(at), x_min), x_max)
        parts.append(
            f'<line class="best" x1="{px(a):.1f}" y1="{_PAD_TOP}" '
            f'x2="{px(a):.1f}" y2="{_HEIGHT - _PAD_BOTTOM}"/>'
        )
        if 0.2 * plot_w < px(a) - _PAD_LEFT < 0.7 * plot_w:  # clear of the end labels
            parts.append(
                f'<text x="{px(a):.1f}" y="{_HEIGHT - 6}" class="tick best-label" '
                f'text-anchor="middle">{escape(_fmt(float(at)))}</text>'
            )
    parts.append("</svg>")
    return Markup("".join(parts))
