"""``scans``: the policies a scan may run, and autonomous scans on the live robot (starting
and aborting one needs the control lease)."""
from __future__ import annotations

from fastapi import APIRouter

from ultrahit.policies import available_policies
from ultrahit.policies.registry import takes_run_folder

from ..deps import MOTION, MOTION_ERRORS, LeaseDep, ServiceDep, checked
from ..models import ScanBody
from ..refusals import error_responses

router = APIRouter(tags=["scans"])


@router.get("/api/policies")
def policies(service: ServiceDep) -> dict:
    pols = available_policies()
    return {"policies": pols, "learned": sorted(n for n in pols if takes_run_folder(n)),
            "default": service.autonomy.public()}


# 404: a run folder named that is not there; 409 also: the console's own model cannot run the policy.
@router.post("/api/scans", responses=error_responses(*MOTION, 404),
             summary="Start an autonomous scan (console in autonomous mode)")
def scan_start(body: ScanBody, service: ServiceDep, _lease: LeaseDep) -> dict:
    return checked(service.start_scan, body.policy, body.subject, body.start, body.motion, body.seed, body.record,
                   body.operator, body.notes, body.run)


# Before /api/scans/{scan_id}, which would take "current" for an id.
@router.get("/api/scans/current")
def scan_current(service: ServiceDep) -> dict:
    return {"scan": service.current_scan()}


@router.post("/api/scans/abort", responses=MOTION_ERRORS)
def scan_abort(service: ServiceDep, _lease: LeaseDep) -> dict:
    return service.abort_scan()


@router.get("/api/scans/{scan_id}", summary="Status and result of a scan", responses=error_responses(404))
def scan_get(scan_id: str, service: ServiceDep) -> dict:
    return service.scan(scan_id)
