"""``benchmarks/sim_speed.py --baseline``: the loop side by side with another checkout, in one run
(figures printed, nothing timed asserted: the machine's load decides the numbers)."""

import pytest

from benchmarks.sim_speed import ROOT, main, side_by_side, side_by_side_markdown


@pytest.mark.timeout(600)
def test_side_by_side_runs_both_trees_alternating_and_reports_each_run():
    res = side_by_side(ROOT, "qp", duration=0.2, rounds=2)  # this tree as its own baseline
    assert [t["tree"] for t in res["trees"].values()] == [str(ROOT), str(ROOT)]
    for tree in res["trees"].values():
        assert len(tree["runs"]) == 2
        for run in tree["runs"]:
            assert run["sim_time_s"] == 0.2 and run["wall_time_s"] > 0 and run["cpu_time_s"] > 0
            assert run["real_time_factor"] == pytest.approx(0.2 / run["wall_time_s"])
        assert tree["best_real_time_factor"] == max(r["real_time_factor"] for r in tree["runs"])
    assert res["speedup"] == pytest.approx(res["trees"]["this"]["best_real_time_factor"]
                                           / res["trees"]["baseline"]["best_real_time_factor"])
    assert len(res["load_average"]) == 3  # before, and after each round
    text = side_by_side_markdown(res)
    assert "| baseline |" in text and "| this |" in text and "load average" in text


def test_a_baseline_without_a_venv_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--baseline", str(tmp_path), "--duration", "1"])
    assert exc.value.code == 2 and f"--baseline: no {tmp_path}/.venv/bin/python" in capsys.readouterr().err


@pytest.mark.timeout(600)
def test_the_tick_split_times_every_part_and_the_whole_tick(capsys):
    from benchmarks.sim_speed import split_markdown
    from coopload.sim.bench import measure_tick_split

    res = measure_tick_split(calls=20, rounds=1, duration=0.2)
    parts = res["parts_us"]
    assert set(parts) >= {"mj_step1_us", "pinocchio_us", "law_us", "grasps_us", "allocate_us", "mj_step2_us",
                          "weld_read_us", "push_us"}
    assert all(us > 0 for name, us in parts.items() if name != "mj_step2_us") and res["tick_cpu_us"] > 0
    parts_sum = sum(parts.values()) - parts["push_us"] / 2
    assert res["rest_us"] == pytest.approx(res["tick_cpu_us"] - parts_sum)
    text = split_markdown(res)
    assert "| pinocchio |" in text and "the rest" in text and "load average" in text
