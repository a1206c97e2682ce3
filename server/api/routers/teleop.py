"""``teleop``: the action vocabulary, placing the probe at a start condition, and the
operator's moves. Moves need the control lease."""
from __future__ import annotations

from fastapi import APIRouter

from ultrahit.core.actions import ACTIONS

from ..deps import MOTION_ERRORS, LeaseDep, ServiceDep, checked
from ..models import ActionBody, EpisodeBody

router = APIRouter(tags=["teleop"])


@router.get("/api/actions")
def actions() -> dict:
    return {"actions": [{"index": a.index, "name": a.name, "key": a.key, "kind": a.kind, "axis": "xyz"[a.axis],
                         "sign": a.sign} for a in ACTIONS], "stop": {"name": "stop", "key": "x"}}


@router.post("/api/episode/reset", responses=MOTION_ERRORS,
             summary="Place the probe at a start condition for a subject")
def reset_episode(body: EpisodeBody, service: ServiceDep, _lease: LeaseDep) -> dict:
    return checked(service.reset_episode, body.subject, body.start, body.motion, body.seed)


@router.post("/api/teleop/action", responses=MOTION_ERRORS)
def teleop_action(body: ActionBody, service: ServiceDep, _lease: LeaseDep) -> dict:
    out = checked(service.teleop, body.action)
    if body.wait:
        out["state"] = service.wait_idle()
    return out


@router.post("/api/teleop/stop", responses=MOTION_ERRORS, summary="End the current stage (UltraBot key x)")
def teleop_stop(service: ServiceDep, _lease: LeaseDep) -> dict:
    return checked(service.teleop, "stop")
