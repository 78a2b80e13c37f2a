"""The multi-process watchdog (`jparking.train.distributed.Watchdog`) in a real subprocess: a
wait past its time-out ends the process with status 3 and one line naming what it did last and
where a restart resumes; the process's own long work inside `working` (compiling) does not."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCRIPT = """
import sys, time
from pathlib import Path
from jparking.train.distributed import Watchdog
w = Watchdog(1.0, Path(sys.argv[1]), enabled=True)
w.progress("step 4")
if sys.argv[2] == "work":
    with w.working("compiling the train step"):
        time.sleep(3.0)
else:
    time.sleep(3.0)
print("went on after 3 s")
"""


def _run(tmp_path, mode):
    (tmp_path / "latest" / "4").mkdir(parents=True, exist_ok=True)
    return subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "latest"), mode], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env=dict(os.environ, JAX_PLATFORMS="cpu"))


def test_a_wait_past_the_timeout_ends_the_process(tmp_path):
    r = _run(tmp_path, "wait")
    assert r.returncode == 3 and "went on" not in r.stdout, (r.stdout, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("process 0: no progress for ") and "after 'step 4'" in line, line
    assert line.endswith(f"restart every process to resume from {tmp_path / 'latest' / '4'}"), line


def test_own_work_is_not_a_wait(tmp_path):
    r = _run(tmp_path, "work")
    assert r.returncode == 0 and "went on after 3 s" in r.stdout, (r.stdout, r.stderr)
