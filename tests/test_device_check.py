"""benchmarks/device_check.py: the stages run as real subprocesses under the budget, the JSON
report holds each one's outcome, and a stage past its share is killed and marked so."""

import json

import pytest

from benchmarks import device_check


def test_env_and_tests_stages_report_to_json(tmp_path):
    report = device_check.main(["--out", str(tmp_path), "--quick", "--only", "env,tests", "--budget-s", "300"])
    assert set(report["stages"]) == {"env", "tests"}
    env, tests = report["stages"]["env"], report["stages"]["tests"]
    assert env["rc"] == 0 and not env["timed_out"]
    assert env["result"]["backend"] == "cpu" and env["result"]["devices"]
    assert tests["rc"] == 0 and "passed" in tests["log_tail"]
    assert "passed" in (tmp_path / "tests.log").read_text()
    assert json.loads((tmp_path / "device_check.json").read_text()) == report


def test_a_stage_past_its_share_of_the_budget_is_killed(tmp_path):
    # env's share of a 2 s budget is 0.2 s: less than importing jax takes
    report = device_check.main(["--out", str(tmp_path), "--only", "env", "--budget-s", "2"])
    env = report["stages"]["env"]
    assert env["timed_out"] and env["rc"] != 0 and "result" not in env


@pytest.mark.parametrize("argv, message", [
    (["--only", "train,gpu"], "--only train,gpu: unknown stage(s) gpu"),
    (["--budget-s", "0"], "--budget-s 0.0: expected a positive number of seconds"),
])
def test_bad_arguments_are_named(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        device_check.main(["--out", str(tmp_path), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
