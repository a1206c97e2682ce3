"""``trials``: scripted batches of scans over subjects, run on their own simulator (never the
live robot), so they need the token but not the control lease."""
from __future__ import annotations

from fastapi import APIRouter

from ..deps import AUTH, REQUEST, ServiceDep, TokenDep, checked
from ..models import TrialBody
from ..refusals import error_responses

router = APIRouter(tags=["trials"])


@router.get("/api/trials")
def trials(service: ServiceDep) -> dict:
    return {"trials": service.trials.list()}


# 404: a run folder named that is not there; 409: the console's own model cannot run the policy.
@router.post("/api/trials", responses=error_responses(*REQUEST, *AUTH, 404, 409),
             summary="Queue a batch of scans over subjects (own simulator, not the live robot)")
def trial_submit(body: TrialBody, service: ServiceDep, _auth: TokenDep) -> dict:
    return checked(service.submit_trials, body.policy, body.subjects, body.split, body.count, list(body.starts),
                   list(body.motions), body.repeats, body.seed, body.run, body.cluster)


@router.get("/api/trials/{trial_id}", responses=error_responses(404))
def trial_get(trial_id: str, service: ServiceDep) -> dict:
    return service.trials.get(trial_id)


@router.post("/api/trials/{trial_id}/cancel", responses=error_responses(*REQUEST, *AUTH, 404, 409))
def trial_cancel(trial_id: str, service: ServiceDep, _auth: TokenDep) -> dict:
    return service.trials.cancel(trial_id)
