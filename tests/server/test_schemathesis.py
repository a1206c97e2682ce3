"""The REST API does what its OpenAPI document says: schemathesis, every check, finds nothing.

Schemathesis reads ``/openapi.json`` of a live console on loopback and sends each operation
generated requests, valid and invalid (about 40 per operation and phase, then sequences of
calls), with the console token and a held control lease (``schemathesis_hooks.py``). Every
check runs: no 5xx, every answered status declared with its body, valid data accepted and
invalid data refused, ``Allow`` on 405s, response times. Bounded in time (``--max-time``) and
on loopback only (the console listens on 127.0.0.1; the hooks talk to the same URL). What
schemathesis writes (its ``.schemathesis/`` store, the JSON report) goes into the test's tmp
dir: it runs there. The summary (cases, failures, failures dropped by the hook) is printed
(``pytest -s``); docs/console.md gives the figures of a run.

A failure prints schemathesis's report: each failure with a ``curl`` line that reproduces it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from console_helpers import TOKEN, live_console

pytest.importorskip("schemathesis", reason="schemathesis is not installed: pip install -e '.[dev]'")

HOOKS = Path(__file__).with_name("schemathesis_hooks.py")
#: The run's time budget (schemathesis shares it across its phases); the test allows more.
MAX_TIME_S = 420
#: On a loaded 2-core machine a trial batch's first learned policy takes tens of seconds to
#: load (torch); slower than this is a failure (the default, 10 s, is a server's, not this one's).
RESPONSE_LIMIT_S = 60


@pytest.mark.slow
@pytest.mark.timeout(MAX_TIME_S + 300)
def test_schemathesis_finds_no_failure_with_all_checks(tmp_path: Path) -> None:
    report_dir = tmp_path / "report"
    work = tmp_path / "schemathesis"  # its cwd: .schemathesis/ and anything else it writes land here
    work.mkdir()
    with live_console(tmp_path / "console") as srv:
        assert srv.api_url.startswith("http://127.0.0.1:"), srv.api_url
        env = {**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS), "ULTRAHIT_FUZZ_URL": srv.api_url,
               "ULTRAHIT_TOKEN": TOKEN}
        cmd = [sys.executable, "-m", "schemathesis.cli", "run", f"{srv.api_url}/openapi.json",
               "--checks", "all", "--max-examples", "40", "--seed", "1", "--workers", "1",
               "--max-time", str(MAX_TIME_S), "--request-timeout", str(RESPONSE_LIMIT_S),
               "--max-response-time", str(RESPONSE_LIMIT_S), "--report", "json", "--report-dir", str(report_dir),
               "--no-color"]
        t0 = time.monotonic()
        proc = subprocess.run(cmd, env=env, cwd=work, capture_output=True, text=True, timeout=MAX_TIME_S + 240)
        took = time.monotonic() - t0
    output = proc.stdout[-12000:] + proc.stderr[-3000:]
    reports = sorted(report_dir.glob("*.json"))
    assert reports, f"schemathesis wrote no report (exit {proc.returncode}):\n{output}"
    report = json.loads(reports[-1].read_text())
    cases = report["test_cases"]
    print(f"\nschemathesis {report['schemathesis_version']}, --checks all: {cases['generated']} cases, "
          f"{cases['with_failures']} with failures, {report.get('filtered', 0)} failure(s) dropped by "
          f"schemathesis_hooks.filter_failure, {len(report['errors'])} error group(s), "
          f"stop: {report['stop_reason']}, {took:.0f} s")
    assert cases["generated"] > 300, f"only {cases['generated']} cases ran:\n{output}"
    assert cases["with_failures"] == 0 and not report["errors"], output
    assert proc.returncode == 0, output
