"""The REST API (``/api/...``), its WebSocket state stream and the operator page.

Read-only endpoints need nothing. Motion and recording endpoints need the console token
(``Authorization: Bearer <token>``) and the control lease (``X-Lease: <lease id>`` from
``POST /api/control/acquire``). The emergency stop needs neither. Every refusal is a 4xx with
a ``detail`` message; request bodies are validated before anything reaches the robot.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import cv2
from fastapi import Body, Depends, FastAPI, Header, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from ultrahit.policies import available_policies
from ultrahit.robot.actions import ACTIONS

from .api_models import (AcquireBody, ActionBody, EpisodeBody, EstopBody, EstopResetBody, ModeBody,
                         RecordingSaveBody, RecordingStartBody, ScanBody, TrialBody)
from .console import ConsoleService
from .errors import ConsoleError, InvalidRequest

log = logging.getLogger(__name__)
WEB_STATIC = Path(__file__).resolve().parent.parent / "web_static"


def _bearer(authorization: Optional[str]) -> Optional[str]:
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else authorization.strip()


def create_app(service: ConsoleService) -> FastAPI:
    """The FastAPI app for a started :class:`ConsoleService`."""
    app = FastAPI(title="UltraHiT Console API", version="0.1.0",
                  description="Robotic carotid ultrasound console: state, teleoperation, recordings, autonomous "
                              "scans, scripted trials and the emergency stop. Motion/recording endpoints need "
                              "`Authorization: Bearer <token>` and the control lease (`X-Lease`).")

    @app.exception_handler(ConsoleError)
    async def _console_error(_req: Request, exc: ConsoleError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": exc.message})

    @app.exception_handler(RequestValidationError)
    async def _invalid(_req: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        parts = []
        for e in errs:
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
            parts.append(f"{loc}: {msg}" if loc else msg)
        return JSONResponse(status_code=422, content={"detail": "; ".join(parts) or "invalid request",
                                                      "errors": json.loads(json.dumps(errs, default=str))})

    # --- auth dependencies -----------------------------------------------------------------
    def token_only(authorization: Optional[str] = Header(None)) -> None:
        service.check_token(_bearer(authorization))

    def controller(authorization: Optional[str] = Header(None),
                   x_lease: Optional[str] = Header(None)) -> Iterator[None]:
        lease = service.authorize(_bearer(authorization), x_lease)
        with service.leases.serving(lease):  # a client blocked on us is not silent
            yield

    def run(fn: Callable[..., Any], *a: Any, **kw: Any) -> Any:
        try:
            return fn(*a, **kw)
        except ValueError as e:  # a library ValueError is the caller's bad value
            raise InvalidRequest(str(e)) from None

    # --- read-only ----------------------------------------------------------------------------
    @app.get("/api/health", tags=["state"])
    def health() -> dict:
        return service.health()

    @app.get("/api/state", tags=["state"], summary="Console state snapshot (pose, force, stage, gate, action...)")
    def state() -> dict:
        return service.state()

    @app.get("/api/config", tags=["state"], summary="What the operator page needs (viser port, limits)")
    def config() -> dict:
        c = service.config
        return {"viser_port": c.viser_port if c.viser else None, "viser_host": c.public_host,
                "token_source": "generated at start (printed in the console log)" if service.token_generated
                else "ULTRAHIT_TOKEN or the console config", "teleop_watchdog_s": c.teleop_watchdog_s,
                "lease_timeout_s": c.lease_timeout_s, "stream_hz": c.stream_hz,
                "dataset_root": str(c.dataset_root)}

    @app.get("/api/image.png", tags=["state"], summary="Latest display ultrasound frame (PNG)",
             response_class=Response)
    def image() -> Response:
        fid, img = service.loop.display_frame()
        if img is None:
            raise ConsoleError("no frame rendered yet")
        ok, buf = cv2.imencode(".png", img)
        return Response(buf.tobytes(), media_type="image/png", headers={"X-Frame": str(fid)})

    @app.get("/api/subjects", tags=["subjects"])
    def subjects() -> dict:
        return service.catalog.listing()

    @app.get("/api/subjects/{subject_id}", tags=["subjects"])
    def subject(subject_id: str) -> dict:
        subj = service.catalog.resolve(subject_id)
        d = subj.to_dict()
        d["split"] = service.catalog.split_of(subject_id)
        return d

    @app.get("/api/policies", tags=["scans"])
    def policies() -> dict:
        return {"policies": available_policies()}

    @app.get("/api/actions", tags=["teleop"])
    def actions() -> dict:
        return {"actions": [{"index": a.index, "name": a.name, "key": a.key, "kind": a.kind, "axis": "xyz"[a.axis],
                             "sign": a.sign} for a in ACTIONS], "stop": {"name": "stop", "key": "x"}}

    @app.get("/api/mode", tags=["mode"])
    def get_mode() -> dict:
        return {"mode": service.state().get("mode")}

    @app.get("/api/control", tags=["control"], summary="Who holds the control lease")
    def control() -> dict:
        return {"lease": service.leases.public(), "watchdog_s": service.config.teleop_watchdog_s}

    # --- control lease -------------------------------------------------------------------------
    @app.post("/api/control/acquire", tags=["control"])
    def acquire(body: AcquireBody, authorization: Optional[str] = Header(None)) -> dict:
        return service.acquire_control(_bearer(authorization), body.client, body.force)

    @app.post("/api/control/heartbeat", tags=["control"], dependencies=[Depends(controller)])
    def heartbeat() -> dict:
        return {"lease": service.leases.public()}

    @app.post("/api/control/release", tags=["control"])
    def release(authorization: Optional[str] = Header(None), x_lease: Optional[str] = Header(None)) -> dict:
        service.check_token(_bearer(authorization))
        service.leases.release(x_lease)
        return {"lease": service.leases.public()}

    # --- motion --------------------------------------------------------------------------------
    @app.put("/api/mode", tags=["mode"], dependencies=[Depends(controller)])
    def set_mode(body: ModeBody) -> dict:
        return service.set_mode(body.mode)

    @app.post("/api/episode/reset", tags=["teleop"], dependencies=[Depends(controller)],
              summary="Place the probe at a start condition for a subject")
    def reset_episode(body: EpisodeBody) -> dict:
        return run(service.reset_episode, body.subject, body.start, body.motion, body.seed)

    @app.post("/api/teleop/action", tags=["teleop"], dependencies=[Depends(controller)])
    def teleop_action(body: ActionBody) -> dict:
        out = run(service.teleop, body.action)
        if body.wait:
            out["state"] = service.wait_idle()
        return out

    @app.post("/api/teleop/stop", tags=["teleop"], dependencies=[Depends(controller)],
              summary="End the current stage (UltraBot key x)")
    def teleop_stop() -> dict:
        return run(service.teleop, "stop")

    # --- recordings ------------------------------------------------------------------------------
    @app.get("/api/recordings", tags=["recordings"])
    def recordings() -> dict:
        return service.recordings()

    @app.post("/api/recordings/start", tags=["recordings"], dependencies=[Depends(controller)])
    def recording_start(body: RecordingStartBody) -> dict:
        return run(service.start_recording, body.subject, body.start, body.motion, body.seed, body.operator,
                   body.notes, body.split)

    @app.post("/api/recordings/save", tags=["recordings"], dependencies=[Depends(controller)])
    def recording_save(body: RecordingSaveBody = Body(default_factory=RecordingSaveBody)) -> dict:
        return service.save_recording(body.notes)

    @app.post("/api/recordings/discard", tags=["recordings"], dependencies=[Depends(controller)])
    def recording_discard() -> dict:
        return service.discard_recording()

    # --- autonomous scans ------------------------------------------------------------------------
    @app.post("/api/scans", tags=["scans"], dependencies=[Depends(controller)],
              summary="Start an autonomous scan (console in autonomous mode)")
    def scan_start(body: ScanBody) -> dict:
        return run(service.start_scan, body.policy, body.subject, body.start, body.motion, body.seed, body.record,
                   body.operator, body.notes)

    @app.get("/api/scans/current", tags=["scans"])
    def scan_current() -> dict:
        return {"scan": service.current_scan()}

    @app.post("/api/scans/abort", tags=["scans"], dependencies=[Depends(controller)])
    def scan_abort() -> dict:
        return service.abort_scan()

    @app.get("/api/scans/{scan_id}", tags=["scans"], summary="Status and result of a scan")
    def scan_get(scan_id: str) -> dict:
        return service.scan(scan_id)

    # --- scripted trials -------------------------------------------------------------------------
    @app.get("/api/trials", tags=["trials"])
    def trials() -> dict:
        return {"trials": service.trials.list()}

    @app.post("/api/trials", tags=["trials"], dependencies=[Depends(token_only)],
              summary="Queue a batch of scans over subjects (own simulator, not the live robot)")
    def trial_submit(body: TrialBody) -> dict:
        return run(service.submit_trials, body.policy, body.subjects, body.split, body.count, list(body.starts),
                   list(body.motions), body.repeats, body.seed)

    @app.get("/api/trials/{trial_id}", tags=["trials"])
    def trial_get(trial_id: str) -> dict:
        return service.trials.get(trial_id)

    @app.post("/api/trials/{trial_id}/cancel", tags=["trials"], dependencies=[Depends(token_only)])
    def trial_cancel(trial_id: str) -> dict:
        return service.trials.cancel(trial_id)

    # --- emergency stop --------------------------------------------------------------------------
    @app.post("/api/estop", tags=["safety"], summary="EMERGENCY STOP (no token needed; latches)")
    def estop(body: EstopBody = Body(default_factory=EstopBody)) -> dict:
        ack = service.emergency_stop(body.source)
        return {**ack, "estop": service.loop.snapshot.get("estop")}

    @app.post("/api/estop/reset", tags=["safety"], dependencies=[Depends(token_only)])
    def estop_reset(body: EstopResetBody) -> dict:
        if not body.confirm:
            raise InvalidRequest("confirm must be true: resetting the emergency stop is a deliberate act")
        return service.reset_estop()

    # --- streaming -------------------------------------------------------------------------------
    @app.websocket("/api/ws")
    async def ws(websocket: WebSocket) -> None:
        """State at ``stream_hz`` (JSON). Send ``{"type": "heartbeat", "lease": ...}`` to keep a
        control lease alive, ``{"type": "estop"}`` to stop."""
        await websocket.accept()
        period = 1.0 / service.config.stream_hz

        async def receive() -> None:
            while True:
                msg = await websocket.receive_text()
                try:
                    data = json.loads(msg)
                except json.JSONDecodeError:
                    await websocket.send_json({"type": "error", "detail": "messages must be JSON"})
                    continue
                kind = data.get("type") if isinstance(data, dict) else None
                if kind == "heartbeat":
                    try:
                        service.leases.renew(data.get("lease"))
                    except ConsoleError as e:
                        await websocket.send_json({"type": "error", "detail": e.message})
                elif kind == "estop":
                    await asyncio.to_thread(service.emergency_stop, str(data.get("source", "websocket")))
                else:
                    await websocket.send_json({"type": "error", "detail": "unknown message type; use "
                                                                          "'heartbeat' or 'estop'"})

        reader = asyncio.create_task(receive())
        try:
            loop = asyncio.get_running_loop()
            next_t = loop.time()
            while not reader.done():
                await websocket.send_json({"type": "state", **service.state()})
                next_t += period
                await asyncio.sleep(max(0.0, next_t - loop.time()))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()
            with contextlib.suppress(BaseException):
                await reader

    jpeg_cache: dict[str, Any] = {"id": -1, "data": b""}

    def latest_jpeg() -> tuple[int, bytes]:
        """The newest display frame as JPEG, encoded once however many clients watch."""
        fid, img = service.loop.display_frame()
        if img is not None and fid != jpeg_cache["id"]:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
            if ok:
                jpeg_cache.update(id=fid, data=buf.tobytes())
        return jpeg_cache["id"], jpeg_cache["data"]

    @app.websocket("/api/ws/frames")
    async def ws_frames(websocket: WebSocket) -> None:
        """The live ultrasound display frames as binary JPEG messages (as rendered, up to
        ``display_fps``); for the operator page and scripts that want video."""
        await websocket.accept()
        last = -1
        poll = 0.25 / service.config.display_fps
        try:
            while True:
                fid, data = latest_jpeg()
                if fid != last and data:
                    await websocket.send_bytes(data)
                    last = fid
                await asyncio.sleep(poll)
        except (WebSocketDisconnect, RuntimeError):
            pass

    # --- operator page ---------------------------------------------------------------------------
    if WEB_STATIC.is_dir():
        app.mount("/static", StaticFiles(directory=WEB_STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(WEB_STATIC / "index.html")

    return app
