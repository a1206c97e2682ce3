"""The ``ultrahit`` entry point: how a long command ends when a person stops it with Ctrl-C."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.rollout.test_generate import CHILD_ENV, FAKE_JOB
from ultrahit.cli.main import RESUME_HINTS, interrupted_line
from ultrahit.data import DatasetReader

# Demonstrations whose jobs are fast fakes, slowed so that Ctrl-C lands mid-run; workers are
# forked, so they run the patched job too. The child takes back Python's own SIGINT handler: a
# test run started in the background of a shell inherits SIGINT ignored, and Python then
# installs none, so the interrupt would never arrive.
CHILD = FAKE_JOB + '''
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
import ultrahit.rollout.generate as gen
from ultrahit.cli.main import main
slow = float(sys.argv[2])
def slowed(*a, **k):
    time.sleep(slow)
    return fake_run_job(*a, **k)
gen.run_job = slowed
sys.exit(main(["generate", "--preset", "tiny", "--train-subjects", "4", "--val-subjects", "0",
               "--workers", "2", "--out", sys.argv[1]]))
'''


def _saved(root: Path) -> int:
    return DatasetReader(root).num_episodes if (root / "meta" / "info.json").exists() else 0


def test_ctrl_c_stops_generate_with_one_line_and_the_next_run_continues(tmp_path):
    script, root = tmp_path / "child.py", tmp_path / "ds"
    script.write_text(CHILD)
    p = subprocess.Popen([sys.executable, str(script), str(root), "1.0"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=CHILD_ENV, start_new_session=True)
    try:
        deadline = time.time() + 90
        while _saved(root) < 1 and time.time() < deadline and p.poll() is None:
            time.sleep(0.2)
        assert p.poll() is None, p.communicate()
        # The terminal sends SIGINT to the whole foreground group: the driver and its workers.
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert interrupted_line("generate") in err
    saved = _saved(root)
    assert 1 <= saved < 4
    # The same command continues with the jobs that were not saved.
    again = subprocess.run([sys.executable, str(script), str(root), "0"], capture_output=True, text=True,
                           env=CHILD_ENV, timeout=120)
    assert again.returncode == 0, again.stderr
    assert _saved(root) == 4


def test_the_interrupted_line_says_how_each_long_command_continues():
    assert "run the same command again" in interrupted_line("views")
    assert "--resume" in interrupted_line("train") and "--resume" in interrupted_line("pretrain")
    assert interrupted_line("serve") == "ultrahit serve: interrupted"
    assert set(RESUME_HINTS) >= {"generate", "views", "table1", "dagger", "train", "pretrain"}
