"""The commands of an install ([project.scripts] in pyproject.toml) and the scripts at the
repository root: each resolves to an importable function that answers --help; a user's mistake
(jparking.errors.UserError) is a one-line message, any other exception keeps its traceback."""

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_every_command_is_listed():
    assert set(SCRIPTS) == {f"jparking-{n}" for n in ("train", "evaluate", "quickstart", "generate", "inspect",
                                                       "convert", "export", "summary")}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_command_resolves_and_answers_help(name, monkeypatch, capsys):
    module, func = SCRIPTS[name].split(":")
    entry = getattr(importlib.import_module(module), func)
    monkeypatch.setattr(sys, "argv", [name, "--help"])  # a console script reads its own command line
    with pytest.raises(SystemExit) as e:
        entry()
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("script", ["train.py", "evaluate.py"])
def test_root_scripts_are_the_commands(script):
    r = subprocess.run([sys.executable, str(REPO / script), "--help"], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "--workdir" in r.stdout


def test_evaluate_a_user_error_is_one_line_and_a_bug_keeps_its_traceback(tmp_path, monkeypatch, capsys):
    from jparking.eval import cli

    assert cli.main(["--out", str(tmp_path)]) == 2  # the model planner without --workdir
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: --planner model needs --workdir" in err

    def bug(args):
        raise ValueError("not the user's doing")

    monkeypatch.setattr(cli, "_main", bug)
    with pytest.raises(ValueError, match="not the user's doing"):
        cli.main(["--out", str(tmp_path)])


def test_train_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    from jparking.train import cli, trainer

    def bug(*args, **kwargs):
        raise ValueError("not the user's doing")

    monkeypatch.setattr(trainer, "train_and_evaluate", bug)
    with pytest.raises(ValueError, match="not the user's doing"):
        cli.main(["--config", str(REPO / "configs" / "tiny.yaml"), "--workdir", str(tmp_path)])


def test_train_a_user_error_is_one_line(tmp_path, monkeypatch, capsys):
    from jparking.errors import UserError
    from jparking.train import cli, trainer

    def mistake(*args, **kwargs):
        raise UserError("checkpoint X does not match the config's network")

    monkeypatch.setattr(trainer, "train_and_evaluate", mistake)
    assert cli.main(["--config", str(REPO / "configs" / "tiny.yaml"), "--workdir", str(tmp_path)]) == 1
    assert capsys.readouterr().err == "error: checkpoint X does not match the config's network\n"


def test_dagger_a_missing_dataset_is_one_line_naming_its_folder(tmp_path, capsys):
    from jparking.train import dagger

    wd = tmp_path / "run"
    args = ["--config", str(REPO / "configs" / "tiny.yaml"), "--workdir", str(wd), "--set", "data.source=directory"]
    assert dagger.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"dagger: error: {wd / 'data'}: no dataset"), err
    assert "--data" not in err  # the command has no such flag: its data live in <workdir>/data
