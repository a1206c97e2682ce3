"""``ultrahit serve``: the console service, the FastAPI app (uvicorn) and viser in one process.

:class:`ConsoleServer` starts everything on background threads (tests and benchmarks use it
directly); :func:`serve` runs it in the foreground until Ctrl-C / SIGTERM.
"""
from __future__ import annotations

import logging
import signal
import socket
import threading
import time
from typing import Any

from .api.app import create_app
from .config import TOKEN_ENV, ConsoleConfig
from .console import ConsoleService
from .heap import limit_malloc_arenas

log = logging.getLogger(__name__)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (for tests)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ConsoleServer:
    """Service + uvicorn + viser, started and stopped together."""

    def __init__(self, config: ConsoleConfig, env_config: Any = None):
        limit_malloc_arenas()  # before the console's threads start
        self.service = ConsoleService(config, env_config)
        self.config = self.service.config
        self.viser: Any = None
        self._uvicorn: Any = None
        self._thread: threading.Thread | None = None

    @property
    def api_url(self) -> str:
        host = "127.0.0.1" if self.config.host in ("0.0.0.0", "") else self.config.host
        return f"http://{host}:{self.config.api_port}"

    @property
    def viser_url(self) -> str | None:
        if self.viser is None:
            return None
        host = "127.0.0.1" if self.config.host in ("0.0.0.0", "") else self.config.host
        return f"http://{host}:{self.viser.port}"

    def start(self, timeout: float = 60.0) -> "ConsoleServer":
        import uvicorn
        self.service.start()
        try:
            if self.config.viser:
                from .viser.console import ViserConsole
                self.viser = ViserConsole(self.service, self.config.host, self.config.viser_port,
                                          detail=self.config.viser_detail)
                self.service.viser_port = self.viser.port
        except OSError as e:  # e.g. the port is taken
            self.service.stop()
            raise RuntimeError(f"the viser console could not start on {self.config.host}:"
                               f"{self.config.viser_port}: {e}") from None
        app = create_app(self.service)
        ucfg = uvicorn.Config(app, host=self.config.host, port=self.config.api_port, log_level=self.config.log_level,
                              ws_ping_interval=5.0, ws_ping_timeout=5.0, lifespan="off")
        self._uvicorn = uvicorn.Server(ucfg)
        self._uvicorn.install_signal_handlers = lambda: None  # signals belong to serve()
        self._thread = threading.Thread(target=self._uvicorn.run, name="uvicorn", daemon=True)
        self._thread.start()
        end = time.monotonic() + timeout
        while not self._uvicorn.started:
            if not self._thread.is_alive() or time.monotonic() > end:
                self.stop()
                raise RuntimeError(f"the API server did not start on {self.config.host}:{self.config.api_port}")
            time.sleep(0.02)
        st = self.service.loop.call("mark_ready")
        log.info("console ready after %d ticks; start-up ran %d ticks late and dropped %d (before the REST API was up; "
                 "the console's figures count from now)", st["ticks"], st["late_ticks"],
                 st["dropped_ticks"])
        return self

    def stop(self) -> None:
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        if self.viser is not None:
            self.viser.stop()
        self.service.stop()

    def __enter__(self) -> "ConsoleServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def serve(config: ConsoleConfig) -> int:
    """Run the console until interrupted; prints the URLs and (if generated) the token."""
    logging.basicConfig(level=getattr(logging, config.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    srv = ConsoleServer(config)
    stop = threading.Event()

    def _signal(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _signal)
    signal.signal(signal.SIGTERM, _signal)
    try:
        srv.start()
    except RuntimeError as e:  # the CLI prints ValueErrors as one clear line
        raise ValueError(str(e)) from None
    cfg = srv.config
    print(f"UltraHiT console: operator page {srv.api_url}/  API docs {srv.api_url}/docs", flush=True)
    if srv.viser_url:
        print(f"                  3-D console   {srv.viser_url}/", flush=True)
    if srv.service.token_generated:
        print(f"Console token (generated; set {TOKEN_ENV} to choose one): {cfg.token}", flush=True)
    else:
        print(f"Console token: from {TOKEN_ENV} / the configuration", flush=True)
    try:
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        print("UltraHiT console: shutting down (an unsaved recording stays in the dataset's journal)", flush=True)
        srv.stop()
    return 0
