"""The commands of an install ([project.scripts] in pyproject.toml) and the scripts at the
repository root: each resolves to an importable function that answers --help."""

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
