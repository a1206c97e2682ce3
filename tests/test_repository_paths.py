"""No committed file names a folder of the machine it was made on.

A shipped model card, a report, a usage line or a default that says ``/work/data/cpu-v2`` is
right on one machine only: a clone elsewhere cannot follow it, and the same path may hold
another dataset a week later. Configs and cards name a dataset by its fingerprint and the
command that makes it, paths in reports are relative to the report or the repository, and a
default that needs data is a required argument or points inside the repository. This test keeps
it so over every tracked text file (``git ls-files``; binary files and this file are skipped).

What counts as a machine path: an absolute path that starts with one of the folders below, where
the path begins (line start, a space, a quote, a backtick, ``(``, ``[``, ``=``, ``,`` or ``:``
before the slash):
- ``/work/``, ``/root/``, ``/home/<user>/``, ``/Users/<user>/``: workspaces and home folders;
- ``/tmp/``, ``/var/tmp/``: scratch space, gone after a reboot and shared by every user.

What is allowed, and why:
- URLs: in ``https://host/work/x`` the slash follows a host name, not the start of a path;
- relative paths such as ``../runs/cpu-v2`` or ``outputs/tmp/x``: the slash follows a name;
- system paths that are the same on every machine (``/dev/null``, ``/usr/bin/chromium``,
  ``/proc/self/status``, ``/etc/...``) and the console's REST paths (``/api/...``, ``/docs``):
  they are not on the list above;
- ``Dockerfile``: its paths are inside the image it builds (the build's scratch file in
  ``/tmp``), not on a machine.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
while not (REPO / "pyproject.toml").is_file() and REPO != REPO.parent:  # wherever tests/ nests this file
    REPO = REPO.parent

#: An absolute path into a workspace, a home folder or scratch space, where a path begins.
MACHINE_PATH = re.compile(r"""(?:^|(?<=[\s"'`(\[=,:]))/(?:work|root|tmp|var/tmp|home/[^/\s]+|Users/[^/\s]+)/""",
                          re.MULTILINE)

#: Files whose absolute paths are not this machine's (see the module docstring).
ALLOWED_FILES = {"Dockerfile"}


def machine_paths(text: str) -> list[tuple[int, str]]:
    """``(line number, line)`` of every line of ``text`` that holds a machine path."""
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1) if MACHINE_PATH.search(line)]


def tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout (git ls-files failed)")
    files = []
    for name in out.decode().split("\0"):
        path = REPO / name
        if not name or name in ALLOWED_FILES or path.resolve() == Path(__file__).resolve() or not path.is_file():
            continue
        head = path.read_bytes()[:8192]
        if b"\0" in head:  # binary: weights, images, parquet
            continue
        files.append(path)
    return files


def test_no_tracked_file_names_a_folder_of_this_machine():
    found = []
    for path in tracked_text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        found += [f"{path.relative_to(REPO)}:{n}: {line[:160]}" for n, line in machine_paths(text)]
    assert not found, ("absolute paths of a machine in committed files (name a dataset by its fingerprint and "
                       "command, write paths relative to the repository):\n" + "\n".join(found))


@pytest.mark.parametrize("text", [
    "dataset: /work/data/cpu-v2", '"dataset": "/work/dagger/cpu-v2g/data"', "--fuzz /work/venv-fuzz/bin/x",
    "python3 -m venv /tmp/lerobot-venv", "cd /root/.cache/x", "see /home/alice/runs/t1", "(`/tmp/uh-compat`)",
    "default=/var/tmp/ds", "/work/main/models", "stop-model:/work/main/models/ultrahit-cpu/stop",
])
def test_machine_paths_are_found(text):
    assert machine_paths(text), text


@pytest.mark.parametrize("text", [
    "https://example.org/work/x", "http://host/tmp/file", "curl -X POST http://127.0.0.1:8000/api/estop",
    "GET /api/state", "/docs", "> /dev/null", "/usr/bin/chromium", "/proc/self/status", "../runs/cpu-v2",
    "outputs/tmp/x", "runs/cpu-v2-dagger/round-04", "data/work/x", "~/work", "/homework", "/tmpfs",
])
def test_ordinary_paths_are_allowed(text):
    assert not machine_paths(text), text
