"""``ultrahit warm``: the simulator's numba kernels compiled once, then loaded from the cache."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from ultrahit.env.kernels import KERNEL_MODULES, kernels


def _warm(cache: Path) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-m", "ultrahit", "warm"], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_kernels_lists_every_numba_function_of_the_simulator() -> None:
    found = kernels()
    assert {name.rsplit(".", 1)[0] for name in found} == set(KERNEL_MODULES)
    assert "ultrahit.robot.control_law.impedance_tick" in found


def test_warm_compiles_into_the_cache_once_and_a_later_process_only_loads(tmp_path: Path) -> None:
    first = _warm(tmp_path / "numba")
    assert "compiled ultrahit.robot.control_law.impedance_tick" in first
    assert any((tmp_path / "numba").rglob("*.nbi")), "no cache index was written"
    second = _warm(tmp_path / "numba")
    assert "already held" in second and "  compiled" not in second, second
