"""``coopload simulate ... --figures``: log-scale error panels, every joint's torque ratio, PNG >= 150 dpi
with a PDF beside it, a caption per figure in metrics.json, and the Fig. 2 montage."""

import json
import struct
import zlib

import pytest
from typer.testing import CliRunner

from coopload.cli.main import app
from coopload.sim import plots

runner = CliRunner()
FIGURES = ("errors", "alpha", "torques", "internal")


def png_dpi(path):
    """Pixels per metre of a PNG's pHYs chunk, as dots per inch (None without the chunk)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    i = 8
    while i < len(data):
        n, kind = struct.unpack(">I4s", data[i : i + 8])
        body = data[i + 8 : i + 8 + n]
        assert zlib.crc32(kind + body) == struct.unpack(">I", data[i + 8 + n : i + 12 + n])[0]
        if kind == b"pHYs":
            x, y, unit = struct.unpack(">IIB", body)
            assert unit == 1  # metres
            return x * 0.0254, y * 0.0254
        i += 12 + n
    return None


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """One short paper run (none, qp) with figures; the figures' axes as they were saved."""
    out = tmp_path_factory.mktemp("fig") / "paper"
    saved = {}
    orig = plots._save

    def spy(fig, path):
        saved[path.rsplit("/", 1)[-1]] = [(ax.get_yscale(), ax.get_ylim(), ax.get_ylabel(), len(ax.get_lines()),
                                           [tuple(line.get_ydata()) for line in ax.get_lines()
                                            if len(line.get_ydata()) == 2])
                                          for ax in fig.axes]
        return orig(fig, path)

    mp = pytest.MonkeyPatch()
    mp.setattr(plots, "_save", spy)
    try:
        res = runner.invoke(app, ["simulate", "paper", "--out", str(out), "--runs", "none,qp", "--duration",
                                  "36.5", "--figures"])
    finally:
        mp.undo()
    assert res.exit_code == 0, res.output
    return out, json.loads((out / "metrics.json").read_text()), saved


def test_every_figure_has_png_at_150_dpi_a_pdf_and_a_caption(short_run):
    out, m, _ = short_run
    checked = 0
    for name in FIGURES:
        entry = m["figures"][name]
        assert entry["files"] == [f"{name}.png", f"{name}.pdf"]
        assert len(entry["caption"]) > 80 and m["scenario"]["name"] in entry["caption"]
        dpi = png_dpi(out / f"{name}.png")
        assert dpi is not None and min(dpi) >= 150
        pdf = (out / f"{name}.pdf").read_bytes()
        assert pdf.startswith(b"%PDF") and 5_000 < len(pdf) < 2_000_000
        checked += 1
    assert checked == len(FIGURES)


def test_error_panels_are_log_scale_and_show_the_compensated_error(short_run):
    _, m, saved = short_run
    axes = saved["errors.png"]
    assert len(axes) == 6
    assert all(scale == "log" for scale, *_ in axes)
    # the bottom of each panel is below the QP run's largest error in the window: it is drawn, not clipped
    qp = m["runs"]["qp"]["max_abs_error"]
    seen = []
    for scale, (lo, hi), label, *_ in axes:
        axis = label.split()[0].strip("|")  # "|pitch error| [rad]"
        assert lo <= qp[axis] < hi
        seen.append(axis)
    assert sorted(seen) == sorted(qp)


def test_torque_figure_has_every_joint_commanded_and_applied_and_the_limit(short_run):
    _, m, saved = short_run
    axes = saved["torques.png"]
    assert len(axes) == 2 * len(m["scenario"]["runs"])  # one panel per run and arm
    checked = 0
    for scale, ylim, label, n_lines, flat in axes:
        assert n_lines == 2 * 7 + 1  # applied and commanded per joint, the limit
        assert (1.0, 1.0) in flat  # the limit line at |tau| / tau_max = 1
        assert ylim[1] > 1.0
        checked += 1
    assert checked == len(axes)
    assert all("τ" in label for _, _, label, *_ in axes[::2])  # the left column has the y label


def test_figures_flag_makes_the_fig2_montage(short_run):
    out, m, _ = short_run
    if not (out / "frames").is_dir():
        pytest.skip("offscreen rendering unavailable (no EGL/OSMesa): no frames, no montage")
    fig2 = m["figures"]["fig2"]
    assert fig2["files"] == ["frames/fig2.png", "frames/fig2.pdf"]
    assert min(png_dpi(out / "frames" / "fig2.png")) >= 150
    assert (out / "frames" / "fig2.pdf").stat().st_size > 10_000
    assert len(fig2["frames"]) == 2 * 3  # front and side: none before, none and qp during
    for f in fig2["frames"]:
        assert (out / f).is_file()
    # the qp and none frames carry their own overlay: no two frames are the same file
    blobs = {(out / f).read_bytes() for f in fig2["frames"]}
    assert len(blobs) == len(fig2["frames"])
