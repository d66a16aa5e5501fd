"""The report's maps say "no data" (hatched grey, a legend entry, counts per region) and never draw an
unmeasured cell as a colour of the map; the wording of forecasts and titles reads once."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analytics.deviation import ContourBins
from analytics.zgrid import ZGrid
from pipelines.report import maps, sections
from pipelines.report.html import level_text, no_forecast_reason
from sensors.runformat import default_profile_path, load_profile


@pytest.fixture(scope="module")
def bins():
    return ContourBins.for_profile(load_profile(default_profile_path()), 1.0)


def _grid(bins, n_z=120, step=6.0):
    rng = np.random.default_rng(1)
    dev = rng.normal(0, 20, (n_z, bins.n_bins))
    lower = np.flatnonzero(np.asarray(bins.regions)[bins.region] == "lower_rail")
    dev[:, lower[10:14]] = np.nan            # 4 bins of the lower rail occluded in every frame
    dev[30:40, 5] = np.nan                   # and a few cells elsewhere
    return ZGrid(17, step, bins.bin_mm, bins.centres_mm, dev), lower


def _figure(monkeypatch, call):
    """The matplotlib figure a map function draws, rendered, and the HTML it returns."""
    got = {}

    def keep(fig, alt="plot", dpi=90):
        fig.canvas.draw()
        got["fig"] = fig
        return "<img>"
    monkeypatch.setattr(maps, "png", keep)
    html = call()
    return got["fig"], html


def _pixel(fig, ax, z, s):
    rgba = np.asarray(fig.canvas.buffer_rgba())
    x, y = ax.transData.transform((z, s))
    return rgba[int(round(rgba.shape[0] - y)), int(round(x)), :3]


def test_counts_of_cells_and_of_bins_never_measured(bins):
    grid, lower = _grid(bins)
    n, total, per = maps.no_data_counts(grid.deviation_um.T, bins)
    assert total == grid.deviation_um.size and n == 4 * 120 + 10
    assert dict((name, (k, m)) for name, k, m in per) == {"upper_rail": (0, 52), "left_insulator": (0, 69),
                                                          "lower_rail": (4, 52), "right_insulator": (0, 69)}


def test_deviation_map_draws_no_data_hatched_grey_with_a_legend_and_a_note(bins, monkeypatch):
    grid, lower = _grid(bins)
    fig, html = _figure(monkeypatch, lambda: maps.deviation_map(grid, bins, [], [], "title"))
    ax = fig.axes[0]
    assert "lower_rail: 4 of 52 bins not measured in any frame" in html and "490 of 29,040 cells" in html
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["no data (occluded, filtered or untrusted): 490 of 29,040 cells"]
    # an unmeasured cell is grey (or its hatch), never white, the map's 0 um
    s_empty = bins.centres_mm[lower[11]]
    grey = [_pixel(fig, ax, z, s_empty + 0.2) for z in np.linspace(200, 700, 40)]
    assert all(abs(int(p[0]) - int(p[1])) < 6 and abs(int(p[1]) - int(p[2])) < 6 for p in grey)   # neutral
    assert max(int(p.min()) for p in grey) < 225 and min(int(p.max()) for p in grey) > 90          # not white
    # names of the regions outside the map, on its right
    side = ax.child_axes   # the secondary axis on the right
    labels = [t.get_text() for t in side[0].get_yticklabels()] if side else []
    assert labels == ["upper_rail", "left_insulator", "lower_rail", "right_insulator"]
    assert not [t for t in ax.texts if t.get_text() in bins.regions]


def test_difference_and_rate_maps_say_no_data_too(bins, monkeypatch):
    grid, _ = _grid(bins)
    prev = dataclasses.replace(grid, deviation_um=grid.deviation_um.copy())
    prev.deviation_um[50:60, 100] = np.nan
    fig, html = _figure(monkeypatch, lambda: maps.difference_map(grid, prev, bins, [], "diff"))
    assert "in either inspection): 500 of 29,040 cells" in fig.axes[0].get_legend().get_texts()[0].get_text()
    assert "lower_rail: 4 of 52 bins" in html
    rows = [{"z_mm": z, "s_mm": float(s), "rate_um_per_shot": None if np.isnan(v) else float(v) * 1e-3}
            for z, col in zip(grid.z_mm, grid.deviation_um) for s, v in zip(bins.centres_mm, col)]
    fig, html = _figure(monkeypatch, lambda: maps.rate_map_plot(rows, bins, []))
    assert "lower_rail: 4 of 52 bins without a rate" in html
    assert "490 of 29,040 cells" in fig.axes[0].get_legend().get_texts()[0].get_text()


def test_forecast_wording_and_titles_read_once():
    assert no_forecast_reason("no forecast: rate not significant (p = 0.3)") == "rate not significant (p = 0.3)"
    assert no_forecast_reason("not approaching the threshold") == "not approaching the threshold"
    assert level_text("none") == "within limits" and level_text("warning") == "warning"
    nan = float("nan")
    row = {"urgency": 1, "region": "upper_rail", "metric": "p99_um", "value_um": 40.0, "level": "none",
           "next_level": "watch", "next_level_shot_count": nan, "forecast_status": "no forecast: rate not significant",
           "next_inspection_rule": "usual interval", "next_inspection_shot_count": 900.0, "shot_count": 600}
    for lv in ("watch", "warning", "limit"):
        row.update({f"{lv}_shot_count": nan, f"{lv}_low_shot_count": nan, f"{lv}_high_shot_count": nan,
                    f"{lv}_um": 100.0, f"{lv}_reached": False})
    html = sections.plan_section([row], "L01")
    assert "no forecast to watch: rate not significant" in html and "no forecast: rate" not in html
