"""Videos: a run renders its frames offscreen while it executes; compose overlays each run's name, t and
alpha and writes per-run MP4s and the runs side by side. Skipped only where offscreen rendering is
unavailable (no EGL/OSMesa)."""

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from coopload.cli.main import app
from coopload.sim import video
from coopload.sim.render import RenderUnavailable, make_renderer
from coopload.sim.scenarios import get, shortened

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is not installed (coopload[sim])")
runner = CliRunner()


@pytest.fixture(scope="module")
def offscreen():
    sc = shortened(get("paper"), 0.5, 1.5, 2.0)
    sim = sc.simulation(sc.runs[0])
    try:
        make_renderer(sim.scene.model, 32, 32).close()
    except RenderUnavailable as exc:
        pytest.skip(f"offscreen rendering unavailable: {exc}")


def frames_of(path):
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def test_two_simulated_seconds_give_the_expected_frames_and_overlays(offscreen, tmp_path):
    sc = shortened(get("paper"), 0.5, 1.5, 2.0)
    vs = video.settings(speedup=1.0, size="160x120")
    results, raws, counts = [], [], []
    for spec in [r for r in sc.runs if r.name in ("analytic", "qp")]:
        sim = sc.simulation(spec)
        raw = str(tmp_path / f".{spec.name}.raw.mp4")
        rec = video.record(sim, raw, vs)
        results.append(sim.execute(render=rec))
        rec.close()
        raws.append(raw)
        counts.append(rec.n)
    assert counts == [60, 60]  # 2 s at 30 fps, real time
    info = video.compose(str(tmp_path), sc, results, raws, counts, vs, still_t=1.0)
    assert sorted(os.listdir(tmp_path)) == ["analytic.mp4", "paper.mp4", "qp.mp4", "still.png"]
    checked = 0
    for name in ("analytic", "qp", "paper"):
        n, secs = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / f"{name}.mp4"))
        assert n == 60 and secs == pytest.approx(2.0, abs=0.05)
        checked += 1
    assert checked == 3
    meta, side = frames_of(tmp_path / "paper.mp4")
    assert tuple(meta["size"]) == tuple(info["side_by_side_size_px"]) and meta["size"][0] == 2 * 160
    assert meta["fps"] == pytest.approx(30)
    # analytic and qp have the same physics here (alpha = 1): their panels differ by the overlay (name)
    head = side[30].shape[0] - 120
    a, q = side[30][head:, :160].astype(int), side[30][head:, 160:].astype(int)
    assert np.abs(a - q)[:30].mean() > 2 * np.abs(a - q)[60:].mean()
    # the push's red arrow is drawn while the push acts (t = 0.5-1.5 s), not before
    def red(img):
        return int(np.sum((img[..., 0] > 120) & (img[..., 1] < 50) & (img[..., 2] < 50)))
    assert red(side[30][head + 40:]) > 10 + red(side[5][head + 40:])


def test_cli_video_writes_mp4s_with_the_stated_speedup_and_leaves_tmpdir_empty(offscreen, tmp_path,
                                                                                   monkeypatch):
    tmpdir = tmp_path / "tmpdir"
    tmpdir.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmpdir))
    out = tmp_path / "paper"
    res = runner.invoke(app, ["simulate", "paper", "--out", str(out), "--runs", "none,qp", "--duration", "36.5",
                              "--no-frames", "--video", "--video-speedup", "36.5", "--video-size", "160x120"])
    assert res.exit_code == 0, res.output
    v = json.loads((out / "metrics.json").read_text())["video"]
    assert v["frames_per_run"] == 30 and v["speedup"] == 36.5  # 36.5 s simulated -> 1 s of video
    assert "--video-speedup 36.5" in v["command"] and v["wall_s_per_simulated_s"] > 0
    assert sorted(os.listdir(out / "video")) == ["none.mp4", "paper.mp4", "qp.mp4", "still.png"]
    n, secs = imageio_ffmpeg.count_frames_and_secs(str(out / v["files"]["side_by_side"]))
    assert n == 30 and secs == pytest.approx(1.0, abs=0.05)
    assert list(tmpdir.iterdir()) == []
