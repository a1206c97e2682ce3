"""The simulator's compiled kernels, compiled once into numba's on-disk cache.

The impedance law (:mod:`ultrahit.robot.control_law`), the probe's contact search
(:mod:`ultrahit.robot.scene`) and the renderer's wall and speckle passes
(:mod:`ultrahit.ultrasound.walls`, :mod:`ultrahit.ultrasound.speckle`) are numba functions with
``cache=True``. A process that finds no cache compiles them at its first scan: measured on this
project's 2-core machine, a first ``ScanEnv`` reset takes ~5 s longer and its process keeps
~50 MB more resident memory (LLVM's), which the console would then carry for its whole session.
:func:`compile_kernels` does that work once, in a process of its own, so every later process
(the console, workers, tests) loads the machine code from the cache. ``make setup`` and the
Docker image run it (``ultrahit warm``).
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field

#: The modules that define the simulator's numba kernels.
KERNEL_MODULES = ("ultrahit.robot.control_law", "ultrahit.robot.scene", "ultrahit.ultrasound.walls",
                  "ultrahit.ultrasound.speckle")


@dataclass
class WarmReport:
    """What :func:`compile_kernels` did.

    Attributes:
        kernels: every kernel (``module.function``) of :data:`KERNEL_MODULES`.
        compiled: those compiled in this call (the cache held no machine code for them), their
            cache now written. Empty when the cache already held everything a scan runs; a
            kernel that is only ever called from another one is compiled into its caller and
            loaded with it.
        seconds: wall time of the warm-up scan.
        cache_dirs: where numba keeps the modules' caches.
    """

    kernels: list[str] = field(default_factory=list)
    compiled: list[str] = field(default_factory=list)
    seconds: float = 0.0
    cache_dirs: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line for a person."""
        done = (f"compiled {len(self.compiled)} of {len(self.kernels)} kernels" if self.compiled
                else f"the cache already held the {len(self.kernels)} kernels' machine code")
        return f"{done} ({self.seconds:.1f} s); cache in {', '.join(self.cache_dirs)}"


def kernels() -> dict[str, object]:
    """Every numba dispatcher of :data:`KERNEL_MODULES`, by ``module.function``."""
    from numba.core.registry import CPUDispatcher
    out: dict[str, object] = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                out[f"{name}.{attr}"] = obj
    return out


def compile_kernels(steps: int = 2) -> WarmReport:
    """Run a ``ScanEnv`` reset and ``steps`` actions on the standard subject, which calls every
    kernel with the argument types a scan uses, and report which were compiled (and written to
    the cache) and which the cache already held. Takes ~4 s with a warm cache, ~9 s without."""
    from ..anatomy import Population
    from ..anatomy.specs import resolve_subject
    from .scan_env import ScanEnv

    found = kernels()
    t0 = time.perf_counter()
    env = ScanEnv()
    env.reset(resolve_subject("standard", Population()), start="good", seed=0)
    for _ in range(steps):
        env.step("forward")
    return WarmReport(kernels=sorted(found), seconds=time.perf_counter() - t0,
                      compiled=sorted(n for n, d in found.items() if sum(d.stats.cache_misses.values())),
                      cache_dirs=sorted({str(d.stats.cache_path) for d in found.values()}))
