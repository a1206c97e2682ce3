"""``reports``: a scan's decision timeline (live while it runs) and the report written when it
ends (:mod:`server.timeline`, :mod:`server.scan_report`). Read-only; no token, like the scan's
own resource ``GET /api/scans/{scan_id}``, which links them."""
from __future__ import annotations

from typing import Any, Literal, Optional

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from ..deps import ServiceDep
from ..refusals import error_responses

router = APIRouter(tags=["reports"])

#: 404: no scan of that id; 409: the scan still runs (its report is written when it ends), the
#: report is being written, or it could not be written.
REPORT_ERRORS = error_responses(404, 409)


class TimelineDecision(BaseModel):
    """One decision of a scan."""

    i: int = Field(..., description="the decision's index in the scan, from 0")
    t: Optional[float] = Field(None, description="scan time of the frame it was taken on (s)")
    stage: int = Field(..., description="1 (transverse, to the bifurcation) or 2 (longitudinal ICA)")
    action: str = Field(..., description="the action taken: a motion's name or `stop`")
    kind: Literal["routine", "corrective", "stop"] = Field(
        ..., description="the stage's routine motion (Forward / +Yaw), another motion, or a stop")
    axis: Optional[Literal["x", "y", "z", "roll", "pitch", "yaw"]] = Field(
        None, description="the probe axis a motion moves along or about (null for a stop)")
    gate: Optional[str] = Field(None, description="the policy's gate choice: routine / corrective")
    stop_prob: Optional[float] = Field(None, description="the Stop Model's P(stop) (learned policies)")
    stop_threshold: Optional[float] = Field(None, description="the stage's stop threshold")
    gate_prob: Optional[float] = Field(None, description="the Corrective Gate's P(corrective), null when not "
                                                         "evaluated")
    note: str = Field("", description="what the policy said of the decision")
    notes: list[str] = Field(default_factory=list, description="flags: force_guard, loop_escape, revisit, settle")
    scores: Optional[dict[str, Optional[float]]] = Field(
        None, description="the frame's view scores (stage1, stage2): simulation only, null on a real robot")


class TimelineOut(BaseModel):
    """A scan's decisions (from ``since`` on)."""

    scan_id: str
    policy: str
    count: int = Field(..., description="decisions so far (all of them once the scan has ended)")
    since: int
    learned: bool = Field(..., description="the decisions carry the Stop Model's probability")
    stop_threshold: Optional[dict[str, float]] = Field(None, description="the stop threshold by stage")
    gate_threshold: Optional[float] = None
    simulation_only: list[str] = Field(default_factory=list, description="fields only the simulator knows")
    axes: list[str] = Field(default_factory=list)
    note_flags: list[str] = Field(default_factory=list)
    decisions: list[TimelineDecision]


class ReportLinks(BaseModel):
    """Where a scan's report is served."""

    report: str
    report_png: str
    timeline: str
    timeline_png: str


class ReportOut(BaseModel):
    """A scan's end-of-scan report: where it stands, where it is, how the scan ended."""

    scan_id: str
    state: Literal["running", "writing", "ready", "failed", "none"] = Field(
        ..., description="running: the report is written when the scan ends; writing; ready; failed")
    folder: Optional[str] = Field(None, description="the report's folder on the console's machine")
    error: Optional[str] = None
    links: ReportLinks
    files: dict[str, str] = Field(default_factory=dict, description="the files written, by link name")
    outcome: str = Field(..., description="one line: success, or the failure class of a failed scan")
    failure_class: Optional[str] = Field(None, description="the paper's class of a failed scan (null on success "
                                                           "or for an interrupted one)")
    ended_by: Optional[str] = None
    result: Optional[dict[str, Any]] = Field(None, description="the scan's metrics (as GET /api/scans/{scan_id})")


PNG = {200: {"content": {"image/png": {}}, "description": "the figure (PNG)"}}


@router.get("/api/scans/{scan_id}/timeline", response_model=TimelineOut, responses=error_responses(404, 409, 422),
            summary="A scan's decisions: stage, P(stop) and threshold, P(corrective), action, notes, view scores")
def scan_timeline(scan_id: str, service: ServiceDep,
                  since: int = Query(0, ge=0, description="leave out the first `since` decisions")) -> dict:
    """Live while the scan runs (the operator page asks for the decisions it has not seen);
    from its saved report once another scan has started."""
    return service.scan_timeline(scan_id, since)


@router.get("/api/scans/{scan_id}/timeline.png", response_class=FileResponse, responses={**PNG, **REPORT_ERRORS},
            summary="The decision timeline of an ended scan (PNG)")
def scan_timeline_png(scan_id: str, service: ServiceDep) -> FileResponse:
    return FileResponse(service.report_file(scan_id, "timeline_png"), media_type="image/png")


@router.get("/api/scans/{scan_id}/report", response_model=ReportOut, responses=error_responses(404),
            summary="The end-of-scan report: state, folder, links, metrics and outcome (failure class)")
def scan_report(scan_id: str, service: ServiceDep) -> dict:
    return service.scan_report(scan_id)


@router.get("/api/scans/{scan_id}/report.png", response_class=FileResponse, responses={**PNG, **REPORT_ERRORS},
            summary="The scan report `ultrahit scan --out` writes: path, force, view scores, key frames (PNG)")
def scan_report_png(scan_id: str, service: ServiceDep) -> FileResponse:
    return FileResponse(service.report_file(scan_id, "report_png"), media_type="image/png")
