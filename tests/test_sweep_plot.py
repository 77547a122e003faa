"""The sweep heatmaps' panels (coopload/sweep/plot.py): absolute colour scales, flat maps said flat."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from coopload.sweep.plot import flat_note, panel  # noqa: E402

X, Y = np.linspace(0.3, 0.7, 5), np.linspace(0.2, 0.6, 4)


def _draw(data, unit="N"):
    fig, ax = plt.subplots()
    bar = panel(fig, ax, X, Y, data, "min s_full over directions", unit, "viridis")
    fig.canvas.draw()
    return fig, ax, bar


def test_a_0p002_N_spread_is_drawn_flat_in_absolute_numbers_without_an_offset():
    data = np.linspace(23.169, 23.171, 20).reshape(5, 4)
    fig, ax, bar = _draw(data)
    assert bar.ax.yaxis.get_offset_text().get_text() == ""
    assert "flat: 23.169 to 23.171 N (spread 0.002 N)" in ax.get_title()
    labels = [t.get_text() for t in bar.ax.get_yticklabels()]
    assert len(labels) == 1 and labels[0].startswith("23.17")
    plt.close(fig)


def test_a_varying_map_keeps_the_datas_limits_and_no_offset():
    data = np.outer(np.linspace(1000.0, 1010.0, 5), np.ones(4))  # a scale matplotlib would offset
    data[0, 0] = np.nan
    fig, ax, bar = _draw(data)
    lo, hi = bar.mappable.get_clim()
    assert (lo, hi) == (pytest.approx(np.nanmin(data)), pytest.approx(np.nanmax(data)))
    assert bar.ax.yaxis.get_offset_text().get_text() == ""
    assert "flat" not in ax.get_title() and "uniformly" not in ax.get_title()
    assert all(float(t.get_text().replace("\u2212", "-")) >= 1000.0 for t in bar.ax.get_yticklabels()
               if t.get_text())
    plt.close(fig)


def test_an_alpha_map_of_ones_says_uniformly_1():
    data = np.ones((5, 4))
    data[2, 1] = np.inf  # no limit binds: blank, not counted
    fig, ax, bar = _draw(data, unit="")
    assert "uniformly 1" in ax.get_title()
    plt.close(fig)
    assert flat_note(np.full((2, 2), np.nan), "N") is None
    assert flat_note(np.array([1.0, 2.0]), "N") is None
