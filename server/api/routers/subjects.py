"""``subjects``: the simulated population a client may name (ids, splits, parameters)."""
from __future__ import annotations

from fastapi import APIRouter

from ..deps import ServiceDep
from ..refusals import error_responses

router = APIRouter(tags=["subjects"])


@router.get("/api/subjects")
def subjects(service: ServiceDep) -> dict:
    return service.catalog.listing()


@router.get("/api/subjects/{subject_id}", responses=error_responses(422))
def subject(subject_id: str, service: ServiceDep) -> dict:
    subj = service.catalog.resolve(subject_id)
    d = subj.to_dict()
    d["split"] = service.catalog.split_of(subject_id)
    return d
