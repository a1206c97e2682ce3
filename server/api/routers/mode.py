"""``mode``: teleoperation or autonomous scanning. Changing it needs the control lease."""
from __future__ import annotations

from fastapi import APIRouter

from ..deps import MOTION_ERRORS, LeaseDep, ServiceDep
from ..models import ModeBody

router = APIRouter(tags=["mode"])


@router.get("/api/mode")
def get_mode(service: ServiceDep) -> dict:
    return {"mode": service.state().get("mode")}


@router.put("/api/mode", responses=MOTION_ERRORS)
def set_mode(body: ModeBody, service: ServiceDep, _lease: LeaseDep) -> dict:
    return service.set_mode(body.mode)
