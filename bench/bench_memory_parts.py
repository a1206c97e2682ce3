"""What the console's resident memory is made of, stage by stage.

    .venv/bin/python bench/bench_memory_parts.py [--run models/ultrahit-cpu] [--subjects S0000,S0001]
        [--backend auto|onnx|torch]

Imports what ``ultrahit serve`` imports, one library at a time, then builds the simulated world
on each subject and loads the learned policy, and prints after each stage the process's VmRSS
with its two parts: RssAnon (memory the process allocated) and RssFile (mapped files, mostly the
text and read-only data of shared libraries: shared with every other process that maps them, and
given back by the kernel under pressure, but counted in VmRSS). Each row's "+" columns are what
that stage added. Run it alone: it reads its own process only, so other jobs do not change its
figures, but it also loads a world, which takes a core for a few seconds. ``--backend`` is the
learned policy's (as ``ultrahit serve --backend``; default ``auto``, the console's): with ONNX
Runtime the process never imports torch, and the table says so.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _status() -> dict[str, int]:
    """VmRSS, RssAnon and RssFile of this process, in MiB."""
    out: dict[str, int] = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in ("VmRSS", "RssAnon", "RssFile"):
            out[key] = int(line.split()[1]) // 1024
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=str(ROOT / "models" / "ultrahit-cpu"),
                    help="learned run folder the policy loads (default: the shipped model)")
    ap.add_argument("--subjects", default="S0000,S0001", help="comma-separated subjects to build, in turn")
    ap.add_argument("--backend", default="auto", choices=["auto", "onnx", "torch"],
                    help="what runs the policy's networks (default: auto, as the console)")
    args = ap.parse_args()
    subjects = [s for s in args.subjects.split(",") if s]
    if not subjects:
        ap.error("--subjects is empty: give one or more subject ids, e.g. S0000,S0001")
    if not Path(args.run).is_dir():
        ap.error(f"--run {args.run} is not a folder: give a learned run folder (e.g. models/ultrahit-cpu)")

    rows: list[tuple[str, dict[str, int]]] = [("python", _status())]

    def stage(name: str) -> None:
        rows.append((name, _status()))

    import numba  # noqa: F401
    import numpy  # noqa: F401
    stage("numpy + numba")
    # Which library to import as its own stage, guessed without importing the project (which
    # would move the project's imports into this stage): the policy below says what it used.
    import importlib.util
    guess = args.backend if args.backend != "auto" else (
        "onnx" if importlib.util.find_spec("onnxruntime") else "torch")
    if guess == "torch":
        import torch  # noqa: F401
    else:
        import onnxruntime  # noqa: F401
    stage("torch" if guess == "torch" else "onnxruntime")
    import mujoco  # noqa: F401
    import pinocchio  # noqa: F401
    stage("mujoco + pinocchio")
    import fastapi  # noqa: F401
    import uvicorn  # noqa: F401
    import viser  # noqa: F401
    stage("fastapi + uvicorn + viser")
    import pyarrow  # noqa: F401
    stage("pyarrow")
    from ultrahit.anatomy import Population
    from ultrahit.env.scan_env import ScanEnv
    stage("ultrahit.env")
    env, pop = ScanEnv(), Population()
    for sid in subjects:
        env.reset(pop.subject(sid))
        stage(f"world on {sid}")
    from ultrahit.policies.registry import make_policy
    policy = make_policy("ultrahit", run=args.run, backend=args.backend)
    backend = policy.models.backend
    stage(f"learned policy loaded ({backend})")
    import server.app  # noqa: F401
    stage("server.app")

    print(f"{'stage':28s} {'VmRSS':>7s} {'anon':>7s} {'files':>7s} {'+VmRSS':>7s} {'+anon':>7s} {'+files':>7s}  (MiB)")
    prev = rows[0][1]
    for name, s in rows:
        print(f"{name:28s} {s['VmRSS']:7d} {s['RssAnon']:7d} {s['RssFile']:7d} {s['VmRSS'] - prev['VmRSS']:+7d} "
              f"{s['RssAnon'] - prev['RssAnon']:+7d} {s['RssFile'] - prev['RssFile']:+7d}")
        prev = s
    print(f"learned policy backend: {backend}; torch imported: {'torch' in sys.modules}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
