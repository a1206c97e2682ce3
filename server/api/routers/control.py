"""``control``: the control lease -- who holds it, taking it (or over), keeping it, giving it
back. Taking and giving back need the token only; they look at a lease given (to renew it, or
to know which one is given back) themselves."""
from __future__ import annotations

from fastapi import APIRouter

from ..deps import AUTH, LEASE_OPTIONAL, MOTION, REQUEST, CredentialsDep, LeaseDep, ServiceDep
from ..models import AcquireBody
from ..refusals import error_responses

router = APIRouter(tags=["control"])


@router.get("/api/control", summary="Who holds the control lease")
def control(service: ServiceDep) -> dict:
    return {"lease": service.leases.public(), "watchdog_s": service.config.teleop_watchdog_s}


@router.post("/api/control/acquire", responses=error_responses(*REQUEST, *AUTH, 409), openapi_extra=LEASE_OPTIONAL,
             summary="Take the control lease (send your current X-Lease to renew it; force to take over)")
def acquire(body: AcquireBody, service: ServiceDep, creds: CredentialsDep) -> dict:
    return service.acquire_control(creds.token, body.client, body.force, lease_id=creds.lease_id)


@router.post("/api/control/heartbeat", responses=error_responses(*MOTION))
def heartbeat(service: ServiceDep, _lease: LeaseDep) -> dict:
    return {"lease": service.leases.public()}


@router.post("/api/control/release", responses=error_responses(*REQUEST, *AUTH), openapi_extra=LEASE_OPTIONAL,
             summary="Give the control lease back (the one sent as X-Lease; another one is left alone)")
def release(service: ServiceDep, creds: CredentialsDep) -> dict:
    service.check_token(creds.token)
    service.leases.release(creds.lease_id)
    return {"lease": service.leases.public()}
