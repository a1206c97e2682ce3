"""``control``: the control lease -- who holds it, taking it (or over), keeping it, giving it
back. Taking and giving back check the lease themselves, so they take the headers directly."""
from __future__ import annotations

from typing import Optional

from fastapi import APIRouter, Header

from ..deps import AUTH, MOTION, LeaseDep, ServiceDep, bearer
from ..guard import error_responses
from ..models import AcquireBody

router = APIRouter(tags=["control"])


@router.get("/api/control", summary="Who holds the control lease")
def control(service: ServiceDep) -> dict:
    return {"lease": service.leases.public(), "watchdog_s": service.config.teleop_watchdog_s}


@router.post("/api/control/acquire", responses=error_responses(*AUTH, 409),
             summary="Take the control lease (send your current X-Lease to renew it; force to take over)")
def acquire(body: AcquireBody, service: ServiceDep, authorization: Optional[str] = Header(None),
            x_lease: Optional[str] = Header(None)) -> dict:
    return service.acquire_control(bearer(authorization), body.client, body.force, lease_id=x_lease)


@router.post("/api/control/heartbeat", responses=error_responses(*MOTION))
def heartbeat(service: ServiceDep, _lease: LeaseDep) -> dict:
    return {"lease": service.leases.public()}


@router.post("/api/control/release", responses=error_responses(401, 403))
def release(service: ServiceDep, authorization: Optional[str] = Header(None),
            x_lease: Optional[str] = Header(None)) -> dict:
    service.check_token(bearer(authorization))
    service.leases.release(x_lease)
    return {"lease": service.leases.public()}
