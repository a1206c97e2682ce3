"""``state``: what the console is doing (health, the state snapshot, the page's settings, the
ultrasound image). Read-only; no token."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from ..deps import FramesDep, ServiceDep
from ..refusals import error_responses

router = APIRouter(tags=["state"])


@router.get("/api/health")
def health(service: ServiceDep) -> dict:
    return service.health()


@router.get("/api/state", summary="Console state snapshot (pose, force, stage, gate, action...)")
def state(service: ServiceDep) -> dict:
    return service.state()


@router.get("/api/config", summary="What the operator page needs (viser port, limits)")
def config(service: ServiceDep) -> dict:
    c = service.config
    return {"viser_port": c.viser_port if c.viser else None, "viser_host": c.public_host,
            "token_source": "generated at start (printed in the console log)" if service.token_generated
            else "ULTRAHIT_TOKEN or the console config", "teleop_watchdog_s": c.teleop_watchdog_s,
            "lease_timeout_s": c.lease_timeout_s, "stream_hz": c.stream_hz,
            "dataset_root": str(c.dataset_root)}


@router.get("/api/image.png", summary="Latest display ultrasound frame (PNG)", response_class=Response,
            responses=error_responses(409, 422))
def image(frames: FramesDep, annotated: bool = False, labels: bool = False) -> Response:
    """The plain frame; ``annotated``: with the depth scale (cm) and orientation marker,
    ``labels``: and the vessel names (simulation only)."""
    fid, png = frames.png(annotated, labels)
    return Response(png, media_type="image/png", headers={"X-Frame": str(fid)})
