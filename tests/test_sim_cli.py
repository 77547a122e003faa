"""``coopload simulate``: bad input exits 2 with a message; a short run writes its outputs."""

import json

import pytest
from typer.testing import CliRunner

from coopload.cli.main import app

runner = CliRunner()


@pytest.mark.parametrize("args, message", [
    (["simulate", "nope", "--out", "x"], "unknown scenario 'nope'"),
    (["simulate", "paper", "--out", "x", "--runs", "none,bogus"], "unknown run 'bogus'"),
    (["simulate", "paper", "--out", "x", "--duration", "5"], "--duration must be"),
    (["simulate", "paper", "--out", "x", "--solver", "magic"], "unknown solver 'magic'"),
    (["simulate", "paper", "--out", "x", "--video", "--video-size", "7x5"], "--video-size: 7x5"),
    (["simulate", "paper", "--out", "x", "--video", "--video-size", "big"], "--video-size: 'big'"),
    (["simulate", "paper", "--out", "x", "--video", "--video-speedup", "0"], "--video-speedup"),
    (["simulate", "paper", "--out", "x", "--video", "--video-speedup", "nan"], "--video-speedup"),
    (["simulate", "paper", "--out", "x", "--figures", "--no-frames"], "--figures needs the frames"),
])
def test_bad_input_exits_2_without_traceback(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output


def test_short_run_writes_metrics_csv_and_plots(tmp_path):
    out = tmp_path / "paper"
    res = runner.invoke(app, ["simulate", "paper", "--out", str(out), "--runs", "none,qp",
                              "--duration", "36.5", "--no-frames"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["runs"]) == {"none", "qp"}
    assert m["scenario"]["push"]["force_N"] == [0.0, 0.0, 25.0]
    for key in ("max_abs_error", "rms_error", "error_at_push", "alpha", "max_torque_ratio", "max_internal",
                "wall_time_s", "sim_time_s", "real_time_factor"):
        assert key in m["runs"]["qp"]
    assert set(m["runs"]["qp"]["max_abs_error"]) == {"x", "y", "z", "roll", "pitch", "yaw"}
    assert m["runs"]["none"]["max_abs_error"]["z"] > 100 * m["runs"]["qp"]["max_abs_error"]["z"]
    for f in ("errors.png", "errors.pdf", "alpha.png", "torques.png", "internal.png", "results.csv"):
        assert (out / f).stat().st_size > 1000
