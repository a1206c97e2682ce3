"""Console configuration: one typed dataclass with documented defaults.

Everything is local by default (``127.0.0.1``); a deployment binds ``0.0.0.0`` inside its
container and publishes the ports. The control token comes from, in order: the config, the
``ULTRAHIT_TOKEN`` environment variable, or a random token generated (and printed) at start.
"""
from __future__ import annotations

import math
import os
import secrets
from dataclasses import dataclass, replace
from pathlib import Path

TOKEN_ENV = "ULTRAHIT_TOKEN"
#: Largest ``subjects_kept`` accepted: at ~50 MB a subject, eight already take 400 MB of the
#: console's 1.5 GiB budget.
MAX_SUBJECTS_KEPT = 8


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"ConsoleConfig.{name} must be a positive number, got {value!r}")


def _port(name: str, value: int) -> None:
    if not (isinstance(value, int) and 0 <= value <= 65535):
        raise ValueError(f"ConsoleConfig.{name} must be a TCP port 0..65535 (0 = any free port), got {value!r}")


@dataclass(frozen=True)
class ConsoleConfig:
    """Settings of ``ultrahit serve``.

    Attributes:
        host: bind address of both servers (default ``127.0.0.1``: this machine only).
        api_port: FastAPI/uvicorn port: REST API, ``/docs`` and the operator page (8000).
        viser_port: viser 3-D console port (8080).
        viser: start the viser console (True); tests that only need the API turn it off.
        viser_detail: 3-D detail, "full" (the Panda's visual meshes, ~100k triangles) or
            "light" (its collision meshes and a coarser skin): for browsers without a GPU.
        public_host: host name the operator page uses in its link to the viser console
            (None: the browser's own host name).
        token: control token for motion and recording endpoints (None: ``ULTRAHIT_TOKEN``,
            else generated at start).
        dataset_root: where recordings are saved (``datasets/console``).
        reports_root: where each autonomous scan's end-of-scan report is saved (``None``: beside
            the dataset, ``<dataset_root>-reports``, e.g. ``datasets/console-reports``).
        population_seed, population_size: the subject population (ids S0000.., splits).
        default_subject: the subject loaded at start, so teleop works at once (``standard``).
        subjects_kept: subjects whose anatomy (its ~50 MB label grid; 1-3 s to build) stays in
            memory after use, so that returning to one is quick (2). Older ones are let go when
            another subject loads, and built again, identically, when chosen again; a subject in
            use (the robot's, a running trial batch's) is never let go. Process-wide: the
            library's anatomy cache (``ultrahit.anatomy.AnatomyCacheConfig``) while the console runs.
        display_fps: ultrasound display frames rendered per second (20; >= 15 required).
        snapshot_hz: state snapshots published per second (50; plots sample at this rate).
        stream_hz: WebSocket state messages per second (20; >= 10 required).
        tick_batch: control ticks run per wake-up of the simulation thread (5 = every 5 ms);
            an emergency stop wakes the thread at once, so this does not add latency.
        max_lag_s: if the simulation falls further behind the wall clock than this (machine
            overloaded), the debt is dropped instead of fast-forwarding; RTF shows it (0.25).
        late_tick_s: a control tick that runs more than this after it fell due counts as late
            (0.025 s: five batches of 5 ms; the snapshot's ``late_ticks``).
        lease_timeout_s: a control lease lapses after this long without a heartbeat (10).
        teleop_watchdog_s: in teleop, the robot holds when the controlling client has been
            silent this long while a motion runs (0.5, as a teleop dead-man).
        plot_window_s: length of the force/torque plots (10).
        estop_stiffness_scale: impedance scale while the emergency stop is latched (0.3).
        max_trial_scans: largest scripted-trial batch accepted (2000).
        max_body_bytes: largest request body accepted (64 KiB; a bigger one is a 413
            before it is parsed; the emergency stop is never refused, its body is cut).
        policy: default autonomous policy (``None``: ``ultrahit`` when its model folder
            loads, else ``expert``; see :mod:`server.policies`).
        run: run folder of the learned policies (``None``: ``models/ultrahit-cpu/`` or
            ``$ULTRAHIT_MODEL``).
        backend: what runs the learned policies' networks (``LearnedPolicyConfig.backend``):
            ``auto`` (ONNX Runtime where the run has a current ONNX export, else torch), ``onnx``
            or ``torch``. ONNX Runtime keeps torch out of the console: ~600 MB less memory.
        allowed_origins: web origins (``"https://lab.example:8443"``) whose pages may open the
            console's WebSockets besides its own and the viser console's (none).
    """

    host: str = "127.0.0.1"
    api_port: int = 8000
    viser_port: int = 8080
    viser: bool = True
    viser_detail: str = "full"
    public_host: str | None = None
    token: str | None = None
    dataset_root: Path = Path("datasets/console")
    reports_root: Path | None = None
    population_seed: int = 2025
    population_size: int = 200
    default_subject: str = "standard"
    subjects_kept: int = 2
    display_fps: float = 20.0
    snapshot_hz: float = 50.0
    stream_hz: float = 20.0
    tick_batch: int = 5
    max_lag_s: float = 0.25
    late_tick_s: float = 0.025
    lease_timeout_s: float = 10.0
    teleop_watchdog_s: float = 0.5
    plot_window_s: float = 10.0
    estop_stiffness_scale: float = 0.3
    max_trial_scans: int = 2000
    max_body_bytes: int = 65536
    allowed_origins: tuple[str, ...] = ()
    policy: str | None = None
    run: Path | None = None
    backend: str = "auto"
    log_level: str = "info"

    def __post_init__(self) -> None:
        _port("api_port", self.api_port)
        _port("viser_port", self.viser_port)
        for name in ("display_fps", "snapshot_hz", "stream_hz", "max_lag_s", "late_tick_s", "lease_timeout_s",
                     "teleop_watchdog_s", "plot_window_s"):
            _positive(name, getattr(self, name))
        if self.viser_detail not in ("full", "light"):
            raise ValueError(f"ConsoleConfig.viser_detail must be 'full' or 'light', got {self.viser_detail!r}")
        if self.backend not in ("auto", "onnx", "torch"):
            raise ValueError(f"ConsoleConfig.backend must be 'auto', 'onnx' or 'torch', got {self.backend!r}")
        if not isinstance(self.tick_batch, int) or not 1 <= self.tick_batch <= 50:
            raise ValueError(f"ConsoleConfig.tick_batch must be an integer in 1..50, got {self.tick_batch!r}")
        if not 0.0 <= self.estop_stiffness_scale <= 1.0:
            raise ValueError(f"ConsoleConfig.estop_stiffness_scale must be in [0, 1], got {self.estop_stiffness_scale}")
        if self.token is not None and len(self.token) < 8:
            raise ValueError("ConsoleConfig.token must be at least 8 characters (or unset to generate one)")
        if not isinstance(self.max_body_bytes, int) or self.max_body_bytes < 1024:
            raise ValueError(f"ConsoleConfig.max_body_bytes must be an integer >= 1024, got {self.max_body_bytes!r}")
        if isinstance(self.allowed_origins, str) or not all(
                isinstance(o, str) and o.startswith(("http://", "https://")) for o in self.allowed_origins):
            raise ValueError("ConsoleConfig.allowed_origins must be a tuple of origins like 'https://host:port', "
                             f"got {self.allowed_origins!r}")
        root = Path(self.dataset_root)
        blocker = next((q for q in (root, *root.parents) if q.exists()), None)
        if blocker is not None and not blocker.is_dir():
            # Found at start, not at the first recording: a session's demonstrations must have
            # somewhere to go before the operator records them.
            raise ValueError(f"dataset folder {root}: {blocker} is a file; give a folder for the recordings "
                             "(created if missing)")
        if isinstance(self.subjects_kept, bool) or not isinstance(self.subjects_kept, int) or not \
                1 <= self.subjects_kept <= MAX_SUBJECTS_KEPT:
            raise ValueError(f"ConsoleConfig.subjects_kept must be an integer in 1..{MAX_SUBJECTS_KEPT}, "
                             f"got {self.subjects_kept!r}")
        if not isinstance(self.max_trial_scans, int) or self.max_trial_scans < 1:
            raise ValueError(f"ConsoleConfig.max_trial_scans must be a positive integer, got {self.max_trial_scans!r}")

    @property
    def reports_dir(self) -> Path:
        """The folder of the end-of-scan reports (:mod:`server.scan_report`)."""
        if self.reports_root is not None:
            return Path(self.reports_root)
        root = Path(self.dataset_root)
        root = root if root.name else root.resolve()  # "." or "/" has no name to extend
        return root.with_name(f"{root.name or 'console'}-reports")

    def resolved(self) -> tuple["ConsoleConfig", bool]:
        """A copy with the token filled in, and whether it was generated here."""
        if self.token:
            return self, False
        env = os.environ.get(TOKEN_ENV, "").strip()
        if env:
            return replace(self, token=env), False
        return replace(self, token=secrets.token_urlsafe(18)), True
