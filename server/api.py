"""The REST API (``/api/...``), its WebSocket state stream and the operator page.

Read-only endpoints need nothing. Motion and recording endpoints need the console token
(``Authorization: Bearer <token>``) and the control lease (``X-Lease: <lease id>`` from
``POST /api/control/acquire``). The emergency stop needs neither, and nothing in its request
can refuse it. Every refusal is a 4xx with a ``detail`` message (documented per endpoint in
the OpenAPI schema); request bodies are size-limited and validated before anything reaches
the robot (see :mod:`server.api_guard`).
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
from ultrahit.policies.registry import takes_run_folder
from ultrahit.robot.actions import ACTIONS

from .api_guard import (BodyLimit, error_responses, estop_source, finite_safe, origin_allowed,
                        validation_detail)
from .api_models import (AcquireBody, ActionBody, EpisodeBody, EstopBody, EstopResetBody, ModeBody,
                         RecordingSaveBody, RecordingStartBody, ScanBody, TrialBody)
from .console import MODES, ConsoleService
from .errors import Conflict, ConsoleError, InvalidRequest, Unavailable
from .image_overlay import ImageGeometry, annotate
from .subjects import SUBJECT_PATTERN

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
        detail, errs = validation_detail(exc.errors())
        return JSONResponse(status_code=422, content={"detail": detail, "errors": errs})

    app.add_middleware(BodyLimit, max_bytes=service.config.max_body_bytes)
    probe = service.env_config.probe
    geometry = ImageGeometry(depth_mm=float(probe.depth_mm), width_mm=float(probe.footprint_mm))
    AUTH = (401, 403, 413, 422)
    MOTION = (401, 403, 409, 413, 422, 428, 503)
    MOTION_ERRORS = error_responses(*MOTION)

    # --- auth dependencies -----------------------------------------------------------------
    def token_only(authorization: Optional[str] = Header(None)) -> None:
        service.check_token(_bearer(authorization))

    def controller(authorization: Optional[str] = Header(None),
                   x_lease: Optional[str] = Header(None)) -> Iterator[None]:
        """Token and control lease (renewed; counted as in flight while the request runs)."""
        lease = service.authorize(_bearer(authorization), x_lease)
        with service.leases.serving(lease):  # a client blocked on us is not silent
            yield

    CONTROLLER = [Depends(controller)]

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
             response_class=Response, responses=error_responses(409))
    def image(annotated: bool = False, labels: bool = False) -> Response:
        """The plain frame; ``annotated``: with the depth scale (cm) and orientation marker,
        ``labels``: and the vessel names (simulation only)."""
        fid, img = service.loop.display_frame()
        if img is None:
            raise Conflict("no frame rendered yet")
        if annotated or labels:
            img = annotate(img, geometry, service.loop.display_labels() if labels else None)
        ok, buf = cv2.imencode(".png", img)
        return Response(buf.tobytes(), media_type="image/png", headers={"X-Frame": str(fid)})

    @app.get("/api/subjects", tags=["subjects"])
    def subjects() -> dict:
        return service.catalog.listing()

    @app.get("/api/subjects/{subject_id}", tags=["subjects"], responses=error_responses(422))
    def subject(subject_id: str) -> dict:
        subj = service.catalog.resolve(subject_id)
        d = subj.to_dict()
        d["split"] = service.catalog.split_of(subject_id)
        return d

    @app.get("/api/policies", tags=["scans"])
    def policies() -> dict:
        pols = available_policies()
        return {"policies": pols, "learned": sorted(n for n in pols if takes_run_folder(n)),
                "default": service.autonomy.public()}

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
    @app.post("/api/control/acquire", tags=["control"], responses=error_responses(*AUTH, 409),
              summary="Take the control lease (send your current X-Lease to renew it; force to take over)")
    def acquire(body: AcquireBody, authorization: Optional[str] = Header(None),
                x_lease: Optional[str] = Header(None)) -> dict:
        return service.acquire_control(_bearer(authorization), body.client, body.force, lease_id=x_lease)

    @app.post("/api/control/heartbeat", tags=["control"], dependencies=[Depends(controller)],
              responses=error_responses(*MOTION))
    def heartbeat() -> dict:
        return {"lease": service.leases.public()}

    @app.post("/api/control/release", tags=["control"], responses=error_responses(401, 403))
    def release(authorization: Optional[str] = Header(None), x_lease: Optional[str] = Header(None)) -> dict:
        service.check_token(_bearer(authorization))
        service.leases.release(x_lease)
        return {"lease": service.leases.public()}

    # --- motion --------------------------------------------------------------------------------
    @app.put("/api/mode", tags=["mode"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def set_mode(body: ModeBody) -> dict:
        return service.set_mode(body.mode)

    @app.post("/api/episode/reset", tags=["teleop"], dependencies=CONTROLLER, responses=MOTION_ERRORS,
              summary="Place the probe at a start condition for a subject")
    def reset_episode(body: EpisodeBody) -> dict:
        return run(service.reset_episode, body.subject, body.start, body.motion, body.seed)

    @app.post("/api/teleop/action", tags=["teleop"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def teleop_action(body: ActionBody) -> dict:
        out = run(service.teleop, body.action)
        if body.wait:
            out["state"] = service.wait_idle()
        return out

    @app.post("/api/teleop/stop", tags=["teleop"], dependencies=CONTROLLER, responses=MOTION_ERRORS,
              summary="End the current stage (UltraBot key x)")
    def teleop_stop() -> dict:
        return run(service.teleop, "stop")

    # --- recordings ------------------------------------------------------------------------------
    @app.get("/api/recordings", tags=["recordings"])
    def recordings() -> dict:
        return service.recordings()

    @app.post("/api/recordings/start", tags=["recordings"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def recording_start(body: RecordingStartBody) -> dict:
        return run(service.start_recording, body.subject, body.start, body.motion, body.seed, body.operator,
                   body.notes, body.split)

    @app.post("/api/recordings/save", tags=["recordings"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def recording_save(body: RecordingSaveBody = Body(default_factory=RecordingSaveBody)) -> dict:
        return service.save_recording(body.notes)

    @app.post("/api/recordings/discard", tags=["recordings"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def recording_discard() -> dict:
        return service.discard_recording()

    # --- autonomous scans ------------------------------------------------------------------------
    @app.post("/api/scans", tags=["scans"], dependencies=CONTROLLER, responses=MOTION_ERRORS,
              summary="Start an autonomous scan (console in autonomous mode)")
    def scan_start(body: ScanBody) -> dict:
        return run(service.start_scan, body.policy, body.subject, body.start, body.motion, body.seed, body.record,
                   body.operator, body.notes, body.run)

    @app.get("/api/scans/current", tags=["scans"])
    def scan_current() -> dict:
        return {"scan": service.current_scan()}

    @app.post("/api/scans/abort", tags=["scans"], dependencies=CONTROLLER, responses=MOTION_ERRORS)
    def scan_abort() -> dict:
        return service.abort_scan()

    @app.get("/api/scans/{scan_id}", tags=["scans"], summary="Status and result of a scan",
             responses=error_responses(404))
    def scan_get(scan_id: str) -> dict:
        return service.scan(scan_id)

    # --- scripted trials -------------------------------------------------------------------------
    @app.get("/api/trials", tags=["trials"])
    def trials() -> dict:
        return {"trials": service.trials.list()}

    @app.post("/api/trials", tags=["trials"], dependencies=[Depends(token_only)], responses=error_responses(*AUTH),
              summary="Queue a batch of scans over subjects (own simulator, not the live robot)")
    def trial_submit(body: TrialBody) -> dict:
        return run(service.submit_trials, body.policy, body.subjects, body.split, body.count, list(body.starts),
                   list(body.motions), body.repeats, body.seed, body.run)

    @app.get("/api/trials/{trial_id}", tags=["trials"], responses=error_responses(404))
    def trial_get(trial_id: str) -> dict:
        return service.trials.get(trial_id)

    @app.post("/api/trials/{trial_id}/cancel", tags=["trials"], dependencies=[Depends(token_only)],
              responses=error_responses(401, 403, 404, 409))
    def trial_cancel(trial_id: str) -> dict:
        return service.trials.cancel(trial_id)

    # --- emergency stop --------------------------------------------------------------------------
    async def latch(source: Any, timeout: float = 1.0) -> dict:
        """Latch on the event loop itself (no worker thread to wait for) and await the ack."""
        req = service.loop.request_estop(source)
        end = asyncio.get_running_loop().time() + timeout
        while not req["done"].is_set():
            if asyncio.get_running_loop().time() > end:
                raise Unavailable("the emergency stop was not acknowledged within 1 s: switch the robot off")
            await asyncio.sleep(0.0005)
        return req["ack"]

    @app.post("/api/estop", tags=["safety"], summary="EMERGENCY STOP (no token needed; latches; any body)",
              responses=error_responses(503),
              openapi_extra={"requestBody": {
                  "required": False, "description": "optional; any body is accepted (a JSON object's 'source' "
                                                    "string is logged)",
                  "content": {"application/json": {"schema": EstopBody.model_json_schema()}}}})
    async def estop(request: Request) -> dict:
        """Latches whatever the request carries: the body (empty, JSON, a form, garbage, too
        long) is only looked at for a ``source`` to log."""
        try:
            body = await asyncio.wait_for(request.body(), 0.2)
        except Exception:  # a slow, broken or absent body must not delay the stop
            body = b""
        return await latch(estop_source(body, request.headers.get("content-type", "")))

    @app.post("/api/estop/reset", tags=["safety"], dependencies=[Depends(token_only)],
              responses=error_responses(*AUTH, 409))
    def estop_reset(body: EstopResetBody) -> dict:
        if not body.confirm:
            raise InvalidRequest("confirm must be true: resetting the emergency stop is a deliberate act")
        return service.reset_estop()

    # --- streaming -------------------------------------------------------------------------------
    async def admit(websocket: WebSocket) -> bool:
        """Accept a WebSocket from an allowed Origin; refuse (HTTP 403) any other web page."""
        ports = [p for p in (service.viser_port,) if p]
        if origin_allowed(websocket.headers.get("origin"), websocket.headers.get("host"), ports,
                          service.config.allowed_origins):
            await websocket.accept()
            return True
        log.warning("WebSocket from origin %r refused", websocket.headers.get("origin"))
        await websocket.close(code=1008)
        return False

    async def on_message(websocket: WebSocket, text: str) -> None:
        """One client message; anything wrong gets an error reply, never a closed stream."""
        try:
            data = json.loads(text)
        except (ValueError, RecursionError):
            if text.strip().lower() in ("estop", "stop"):
                await latch("websocket")
                return
            await websocket.send_json({"type": "error", "detail": "messages must be JSON objects: "
                                       "{\"type\": \"heartbeat\", \"lease\": \"<id>\"} or {\"type\": \"estop\"}"})
            return
        kind = data.get("type") if isinstance(data, dict) else None
        if kind == "estop":  # whatever else the message carries
            ack = await latch(data.get("source", "websocket"))
            await websocket.send_json({"type": "estop", **finite_safe(ack)})
        elif kind == "heartbeat":
            lease = data.get("lease")
            if not isinstance(lease, str) or not lease.strip():
                await websocket.send_json({"type": "error", "detail": "a heartbeat needs 'lease': the lease id "
                                           "string from POST /api/control/acquire"})
                return
            try:
                service.leases.renew(lease)
            except ConsoleError as e:
                await websocket.send_json({"type": "error", "detail": e.message})
        else:
            await websocket.send_json({"type": "error", "detail": "unknown message type; use 'heartbeat' or 'estop'"})

    @app.websocket("/api/ws")
    async def ws(websocket: WebSocket, stream: bool = True) -> None:
        """State at ``stream_hz`` (JSON; ``stream=false``: none, for a heartbeat-only socket).
        Send ``{"type": "heartbeat", "lease": ...}`` to keep a control lease alive,
        ``{"type": "estop"}`` to stop. A bad message gets ``{"type": "error", "detail": ...}``."""
        if not await admit(websocket):
            return
        period = 1.0 / service.config.stream_hz

        async def receive() -> None:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                text = msg.get("text")
                if text is None:
                    text = (msg.get("bytes") or b"").decode("utf-8", "replace")
                try:
                    await on_message(websocket, text)
                except (WebSocketDisconnect, RuntimeError):
                    return
                except Exception as e:  # keep the stream: report instead
                    log.exception("WebSocket message failed")
                    with contextlib.suppress(Exception):
                        await websocket.send_json({"type": "error", "detail": f"message failed: {e}"})

        reader = asyncio.create_task(receive())
        try:
            loop = asyncio.get_running_loop()
            next_t = loop.time()
            while not reader.done():
                if stream:
                    await websocket.send_json({"type": "state", **service.state()})
                next_t += period
                await asyncio.sleep(max(0.0, next_t - loop.time()))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()
            with contextlib.suppress(BaseException):
                await reader

    jpeg_cache: dict[tuple[bool, bool], tuple[int, bytes]] = {}

    def latest_jpeg(annotated: bool, labels: bool) -> tuple[int, bytes]:
        """The newest display frame as JPEG, encoded once per view however many clients watch."""
        key = (annotated, labels)
        fid, img = service.loop.display_frame()
        cid, data = jpeg_cache.get(key, (-1, b""))
        if img is not None and fid != cid:
            if annotated or labels:
                img = annotate(img, geometry, service.loop.display_labels() if labels else None)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
            if ok:
                cid, data = fid, buf.tobytes()
                jpeg_cache[key] = (cid, data)
        return cid, data

    @app.websocket("/api/ws/frames")
    async def ws_frames(websocket: WebSocket, annotated: bool = True, labels: bool = False) -> None:
        """The live ultrasound display frames as binary JPEG messages (as rendered, up to
        ``display_fps``); ``annotated`` (default): with the depth scale in cm and the
        orientation marker; ``labels``: also the vessel names (simulation only)."""
        if not await admit(websocket):
            return
        last = -1
        poll = 0.25 / service.config.display_fps
        try:
            while True:
                fid, data = latest_jpeg(annotated, labels)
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

    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        """The schema with the valid values as enums (actions, policies; modes are Literals)
        and the accepted subject forms as a pattern: what a client or fuzzer can send."""
        if app.openapi_schema:
            return app.openapi_schema
        schema = base_openapi()
        comps = schema.get("components", {}).get("schemas", {})
        actions = [a.name for a in ACTIONS] + [a.key for a in ACTIONS] + ["stop", "x"]
        policies = sorted(available_policies())
        for name, model in comps.items():
            props = model.get("properties", {})
            if name in ("ScanBody", "TrialBody") and "policy" in props:
                pol = props["policy"]
                # An optional field is anyOf [string, null]: the names go on the string branch.
                target = next((b for b in pol.get("anyOf", []) if b.get("type") == "string"), pol)
                target["enum"] = policies
            if name == "ActionBody" and "action" in props:
                props["action"]["enum"] = actions
            if "subject" in props:
                props["subject"]["pattern"] = SUBJECT_PATTERN
            if name == "ModeBody" and "mode" in props:
                props["mode"].setdefault("enum", list(MODES))
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
