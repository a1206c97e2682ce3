"""``recordings``: the dataset's episodes, and recording a teleoperated one (needs the control
lease)."""
from __future__ import annotations

from fastapi import APIRouter, Body

from ..deps import MOTION_ERRORS, LeaseDep, ServiceDep, checked
from ..models import RecordingSaveBody, RecordingStartBody

router = APIRouter(tags=["recordings"])


@router.get("/api/recordings")
def recordings(service: ServiceDep) -> dict:
    return service.recordings()


@router.post("/api/recordings/start", responses=MOTION_ERRORS)
def recording_start(body: RecordingStartBody, service: ServiceDep, _lease: LeaseDep) -> dict:
    return checked(service.start_recording, body.subject, body.start, body.motion, body.seed, body.operator,
                   body.notes, body.split)


@router.post("/api/recordings/save", responses=MOTION_ERRORS)
def recording_save(service: ServiceDep, _lease: LeaseDep,
                   body: RecordingSaveBody = Body(default_factory=RecordingSaveBody)) -> dict:
    return service.save_recording(body.notes)


@router.post("/api/recordings/discard", responses=MOTION_ERRORS)
def recording_discard(service: ServiceDep, _lease: LeaseDep) -> dict:
    return service.discard_recording()
