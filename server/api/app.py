"""The console's FastAPI app: the routers, the error bodies, the body limit and the operator
page, put together for one :class:`~server.console.ConsoleService`."""
from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from ..console import ConsoleService
from .frames import DisplayFrames
from .guard import BodyLimit
from .openapi import install_document
from .refusals import install_error_handlers
from .routers import control, mode, recordings, reports, safety, scans, state, stream, subjects, teleop, trials

WEB_STATIC = Path(__file__).resolve().parents[2] / "web_static"

# In this order the tags first appear in the OpenAPI document, which is the order of the
# groups on the /docs page.
ROUTERS = (state.router, subjects.router, scans.router, reports.router, teleop.router, mode.router,
           control.router, recordings.router, trials.router, safety.router, stream.router)


def index() -> FileResponse:
    """The operator page."""
    return FileResponse(WEB_STATIC / "index.html")


def create_app(service: ConsoleService) -> FastAPI:
    """The FastAPI app for a started :class:`ConsoleService`."""
    app = FastAPI(title="UltraHiT Console API", version="0.1.0",
                  description="Robotic carotid ultrasound console: state, teleoperation, recordings, autonomous "
                              "scans, scripted trials and the emergency stop. Motion/recording endpoints need "
                              "`Authorization: Bearer <token>` and the control lease (`X-Lease`).")
    app.state.service = service  # what server.api.deps.get_service hands the handlers
    app.state.frames = DisplayFrames(service)
    install_error_handlers(app)
    app.add_middleware(BodyLimit, max_bytes=service.config.max_body_bytes)
    for router in ROUTERS:
        app.include_router(router)
    if WEB_STATIC.is_dir():
        app.mount("/static", StaticFiles(directory=WEB_STATIC), name="static")
    app.add_api_route("/", index, methods=["GET"], include_in_schema=False)
    install_document(app, service.catalog.pattern())
    return app
