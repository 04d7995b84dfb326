"""Server-rendered SVG slices of the posterior."""

from __future__ import annotations

import math
import re

import pytest

from prefopt.exceptions import InputDataError
from prefopt.session.web.plots import slice_svg


def _points(svg: str, element: str) -> list[tuple[float, float]]:
    match = re.search(rf'<{element} class="[a-z]+"(?: fill="none")? points="([^"]+)"', svg)
    assert match is not None
    return [tuple(float(v) for v in p.split(",")) for p in match.group(1).split()]  # type: ignore[misc]


def test_slice_has_one_mean_point_per_value_and_a_closed_band():
    x = [0.0, 0.25, 0.5, 0.75, 1.0]
    mean = [0.0, 1.0, 2.0, 1.0, 0.0]
    svg = str(slice_svg("step_length", x, mean, [0.1] * 5, at=0.5, unit="m"))
    assert svg.startswith("<svg") and svg.endswith("</svg>")
    line = _points(svg, "polyline")
    band = _points(svg, "polygon")
    assert len(line) == 5 and len(band) == 10
    # SVG y grows downwards: the peak of the mean is the smallest y.
    assert min(line, key=lambda p: p[1]) == line[2]
    assert 'class="best"' in svg and "step_length (m)" in svg


def test_slice_mean_lies_inside_its_band():
    x = [float(i) for i in range(6)]
    mean = [math.sin(v) for v in x]
    svg = str(slice_svg("a", x, mean, [0.5] * 6))
    line = _points(svg, "polyline")
    band = _points(svg, "polygon")
    upper, lower = band[:6], band[6:][::-1]
    for (_, y), (_, hi), (_, lo) in zip(line, upper, lower):
        assert hi <= y <= lo


def test_slice_escapes_the_name_and_unit():
    svg = str(slice_svg("<b>", [0.0, 1.0], [0.0, 1.0], [0.0, 0.0], unit="&"))
    assert "<b>" not in svg and "&lt;b&gt;" in svg and "&amp;" in svg


def test_slice_of_a_flat_zero_std_posterior_has_finite_coordinates():
    svg = str(slice_svg("a", [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]))
    assert all(math.isfinite(c) for p in _points(svg, "polyline") for c in p)


@pytest.mark.parametrize(
    ("x", "mean", "std", "match"),
    [
        ([0.0, 1.0], [0.0], [0.0, 0.0], "common length"),
        ([0.0], [0.0], [0.0], "common length"),
        ([0.0, 1.0], [0.0, float("nan")], [0.0, 0.0], "NaN"),
        ([0.0, float("inf")], [0.0, 0.0], [0.0, 0.0], "NaN or infinite"),
    ],
)
def test_slice_rejects_bad_input(x, mean, std, match):
    with pytest.raises(InputDataError, match=match):
        slice_svg("a", x, mean, std)
