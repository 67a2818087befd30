"""The evaluation plots give every curve its own colour, also past matplotlib's 10-colour cycle."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from model import plots  # noqa: E402


def _line_colours(curves: int) -> list[tuple[float, ...]]:
    fig, ax = plt.subplots()
    plots._one_colour_per_curve(ax, curves)
    lines = [ax.plot([0, 1], [0, i])[0] for i in range(curves)]
    colours = [matplotlib.colors.to_rgba(line.get_color()) for line in lines]
    plt.close(fig)
    return colours


@pytest.mark.parametrize("curves", [12, 20])
def test_many_curves_get_distinct_colours(curves: int) -> None:
    assert len(set(_line_colours(curves))) == curves


def test_few_curves_keep_the_default_cycle() -> None:
    default = [matplotlib.colors.to_rgba(c) for c in plt.rcParams["axes.prop_cycle"].by_key()["color"]]
    assert _line_colours(4) == default[:4]

