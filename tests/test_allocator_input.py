"""Bad input gets a clear error naming the field, through the schema and the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import AllocationRequest

ROOT = Path(__file__).resolve().parents[1]
GOOD_ARM = {"grasp": [0.25, 0, 0]}
J6x2 = [[1.0, 0.0]] * 6


def base(**kw):
    req = {"arms": [{"grasp": [-0.25, 0, 0], "disturbance": {"force": [0, 0, 25]}}, dict(GOOD_ARM)]}
    req.update(kw)
    return req


def errors_of(data):
    with pytest.raises(ValidationError) as exc:
        AllocationRequest.model_validate(data)
    return format_validation_error(exc.value)


BAD = [
    ("non-finite", base(desired_wrench={"force": [0, 0, float("nan")]}), "desired_wrench.force.2", "finite"),
    ("infinite", base(arms=[{"grasp": [float("inf"), 0, 0]}]), "arms.0.grasp.0", "finite"),
    ("short vector", base(arms=[{"grasp": [0, 0]}]), "arms.0.grasp", "at least 3"),
    ("jacobian rows", base(arms=[{"grasp": [0, 0, 0], "jacobian": [[1.0]] * 5, "bias": [0.0]}]),
     "arms.0.jacobian", "at least 6"),
    ("jacobian ragged", base(arms=[{"grasp": [0, 0, 0], "jacobian": [[1.0, 2.0]] * 5 + [[1.0]], "bias": [0, 0]}]),
     "arms.0.jacobian", "rows differ"),
    ("bias length", base(arms=[{"grasp": [0, 0, 0], "jacobian": J6x2, "bias": [0.0]}]), "arms.0.bias", "'bias' has 1"),
    ("torque_limit length", base(arms=[{"grasp": [0, 0, 0], "jacobian": J6x2, "bias": [0, 0],
                                        "torque_limit": [1.0]}]), "arms.0.torque_limit", "'torque_limit' has 1"),
    ("zero arms", base(arms=[]), "arms", "at least 1"),
    ("nine arms", base(arms=[GOOD_ARM] * 9), "arms", "at most 8"),
    ("zero share", base(arms=[{"grasp": [0, 0, 0], "share": {"mass": 0}}]), "arms.0.share.mass", "greater than"),
    ("negative limit", base(arms=[{"grasp": [0, 0, 0], "jacobian": J6x2, "bias": [0, 0],
                                   "torque_limit": [-1.0, 2.0]}]), "arms.0.torque_limit.0", "greater than"),
    ("zero internal limit", base(internal_limit={"force": 0.0}), "internal_limit.force", "greater than"),
    ("alpha above 1", base(alpha=1.5), "alpha", "less than or equal to 1"),
    ("alpha below 0", base(alpha=-0.1), "alpha", "greater than or equal to 0"),
    ("unknown method", base(method="lp"), "method", "'qp' or 'analytic'"),
    ("unknown solver", base(solver="gurobi"), "solver", "available: proxsuite, osqp, daqp"),
    ("robot mixed with jacobian", base(object_position=[0, 0.7, 0],
                                       arms=[{"robot": "iiwa14", "q": [0] * 7, "jacobian": J6x2, "bias": [0, 0]}]),
     "arms.0", "not both"),
    ("unknown field", base(arms=[{"grasp": [0, 0, 0], "jacobain": J6x2}]), "arms.0.jacobain", "Extra inputs"),
    ("zero quaternion", base(object_orientation=[0, 0, 0, 0]), "object_orientation", "non-zero"),
]


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_input_names_field(case):
    _, data, field, words = case
    errs = errors_of(data)
    assert any(e["field"] == field and words in e["message"] for e in errs), errs


def run_cli(*args, stdin=None):
    return subprocess.run([sys.executable, "-m", "coopload.cli.main", *args], input=stdin, capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def test_cli_allocates_example_and_list():
    out = run_cli("allocate", "examples/paper.json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["status"] == "optimal" and res["alpha"] == 1.0
    # the paper's arm-2 compensation: f2 = share - 25 N, m2 = -12.5 N*m about y
    assert res["arms"][1]["wrench"]["force"][2] == pytest.approx(33.9 / 2 - 25.0)
    assert res["arms"][1]["wrench"]["torque"][1] == pytest.approx(-12.5)
    assert res["residual"]["force"] == pytest.approx([0, 0, 0], abs=1e-12)
    req = json.loads((ROOT / "examples/paper.json").read_text())
    listed = run_cli("allocate", "-", stdin=json.dumps([req, dict(req, method="analytic")]))
    assert listed.returncode == 0, listed.stderr
    both = json.loads(listed.stdout)
    assert [r["method"] for r in both] == ["qp", "analytic"]


def test_cli_refuses_nan_literal_with_field_name():
    text = json.dumps(base(desired_wrench={"force": [0, 0, float("nan")]}))
    assert "NaN" in text  # what Python's json writes
    out = run_cli("allocate", "-", stdin=text)
    assert out.returncode == 2
    assert "desired_wrench.force.2" in out.stderr and "finite" in out.stderr
    assert "Traceback" not in out.stderr
    out = run_cli("allocate", "-", stdin=text.replace("NaN", "Infinity"))
    assert out.returncode == 2 and "desired_wrench.force.2" in out.stderr


def test_cli_bad_input_exit_2_with_paths():
    bad = [base(), base(arms=[{"grasp": [0, 0, 0], "jacobian": [[1.0]] * 5, "bias": [0.0]}])]
    out = run_cli("allocate", "-", stdin=json.dumps(bad))
    assert out.returncode == 2
    assert "1.arms.0.jacobian" in out.stderr and "Traceback" not in out.stderr
    out = run_cli("allocate", "-", stdin="{not json")
    assert out.returncode == 2 and "invalid JSON" in out.stderr
    out = run_cli("allocate", "/nonexistent.json")
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_cli_robot_q_length_is_named():
    req = base(object_position=[0, 0.7, 0], arms=[{"robot": "iiwa14", "q": [0.0] * 6}])
    out = run_cli("allocate", "-", stdin=json.dumps(req))
    assert out.returncode == 2
    assert "arms.0.q" in out.stderr and "7 joints" in out.stderr


def test_cli_solvers_lists_all_with_versions():
    out = run_cli("solvers")
    assert out.returncode == 0
    for name in ("proxsuite", "osqp", "daqp", "quadprog", "clarabel", "piqp", "casadi"):
        line = next(l for l in out.stdout.splitlines() if l.startswith(name))
        assert any(c.isdigit() for c in line)
