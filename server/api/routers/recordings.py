"""``recordings``: the dataset's episodes, recording a teleoperated one (needs the control
lease), and replaying a saved one frame by frame (read through ``ultrahit.data``'s reader:
:mod:`server.replay`; no token, like the other reads)."""
from __future__ import annotations

from typing import Any, Literal, Optional

from fastapi import APIRouter, Body, Path
from fastapi.responses import Response
from pydantic import BaseModel, Field

from ..deps import MOTION_ERRORS, LeaseDep, ServiceDep, checked
from ..models import RecordingSaveBody, RecordingStartBody
from ..refusals import error_responses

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


# --- replay ------------------------------------------------------------------------------------
# The paths take integers only (Starlette's ``int`` convertor): /api/recordings/start stays the
# POST it is, and a GET there is a 405, not "no episode 'start'".

#: 404: no such episode or frame (or nothing saved yet); 409: the dataset cannot be read now.
REPLAY_ERRORS = error_responses(404, 409)
EpisodeIndex = Path(..., ge=0, description="the episode's index in the dataset (`GET /api/recordings`)")
FrameIndex = Path(..., ge=0, description="the frame's index within the episode, from 0")


class ReplayAction(BaseModel):
    """The decision a frame recorded."""

    index: int = Field(..., description="action index 0..11, or -1 on a stop frame")
    name: str = Field(..., description="the action's name, or `stop`")
    stop: bool = Field(..., description="the frame ends its stage")
    routine: Optional[bool] = Field(None, description="the stage's routine motion (null on a stop)")


class ReplayPose(BaseModel):
    """The probe-tip pose the frame was recorded at."""

    frame: Literal["world"] = "world"
    position_m: list[float] = Field(..., min_length=3, max_length=3)
    wxyz: list[float] = Field(..., min_length=4, max_length=4, description="unit quaternion")


class ReplayImage(BaseModel):
    """The recorded ultrasound frame: the dataset's own PNG (grey, one channel)."""

    media_type: Literal["image/png"] = "image/png"
    height: int
    width: int
    url: str = Field(..., description="the PNG alone, byte for byte as stored")
    png_base64: Optional[str] = Field(None, description="the stored PNG bytes, base64 (left out with image=false)")


class ReplayFrameOut(BaseModel):
    """One saved frame, exactly as the dataset holds it."""

    episode_index: int
    frame_index: int
    length: int = Field(..., description="frames in the episode")
    timestamp: float = Field(..., description="s since the episode's first frame")
    action: ReplayAction
    labels: dict[str, Any] = Field(..., description="every `label.*` feature by its short name (stage, gate, "
                                                    "stop, distances d1..d6, view_scores: simulation only); "
                                                    "null where the dataset says not available")
    pose: ReplayPose
    force_torque: list[Optional[float]] = Field(..., description="wrist F/T sensor: fx fy fz (N), tx ty tz (N m)")
    image: ReplayImage


@router.get("/api/recordings/{episode_index:int}", responses=REPLAY_ERRORS,
            summary="A saved episode's metadata and steps (actions and labels, no images)")
def recording_episode(service: ServiceDep, episode_index: int = EpisodeIndex) -> dict:
    return service.replay.episode(episode_index)


@router.get("/api/recordings/{episode_index:int}/frames/{frame_index:int}", responses=REPLAY_ERRORS,
            response_model=ReplayFrameOut, summary="One saved frame: image, probe pose, action and labels")
def recording_frame(service: ServiceDep, episode_index: int = EpisodeIndex, frame_index: int = FrameIndex,
                    image: bool = True) -> dict:
    """``image=false`` leaves the PNG out (its ``url`` serves it alone)."""
    return service.replay.frame(episode_index, frame_index).public(with_image=image)


@router.get("/api/recordings/{episode_index:int}/frames/{frame_index:int}/image.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}, "description": "the stored PNG, byte for byte"},
                       **REPLAY_ERRORS},
            summary="One saved frame's ultrasound image (the stored PNG)")
def recording_frame_image(service: ServiceDep, episode_index: int = EpisodeIndex,
                          frame_index: int = FrameIndex) -> Response:
    return Response(service.replay.frame(episode_index, frame_index).png, media_type="image/png")
