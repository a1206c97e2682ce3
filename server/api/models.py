"""Request bodies of the REST API (pydantic). Unknown fields are refused, so a typo is a 422
with its name rather than a silently ignored setting."""
from __future__ import annotations

from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from ultrahit.core.actions import get_action
from ultrahit.rollout.executors import ADDRESS_PATTERN

SEED = Field(0, ge=0, lt=2**31, description="random seed of the start pose / motion (integer >= 0)")


class _Body(BaseModel):
    # Booleans are strict: only JSON true / false. Pydantic's lax mode would take "yes", 1 or
    # "on" as true, and a deliberate act (resetting the e-stop, taking control by force) must
    # not be triggered by a value the client never meant as a yes.
    model_config = ConfigDict(extra="forbid")

    @field_validator("seed", "count", "repeats", mode="before", check_fields=False)
    @classmethod
    def _json_integer(cls, v: Any) -> Any:
        # Lax mode would read "5" or true as an integer too; the document says a JSON integer,
        # which JSON Schema takes to include 5.0 (so StrictInt, which refuses 5.0, will not do).
        if isinstance(v, (bool, str)):
            raise ValueError(f"must be a JSON number with an integer value, got {v!r}")
        return v


class AcquireBody(_Body):
    client: str = Field(..., min_length=1, max_length=64, description="who takes control (shown to everyone)")
    force: StrictBool = Field(False, description="take control from another client deliberately")


class ModeBody(_Body):
    mode: Literal["teleop", "autonomous"]


class ActionBody(_Body):
    action: str = Field(..., description="action name ('forward', 'yaw+', ...), UltraBot key ('i', '9', ...) "
                                         "or 'stop' / 'x' to end the current stage")
    wait: StrictBool = Field(False, description="return only when the decision has finished (~0.67 s)")

    @field_validator("action")
    @classmethod
    def _known(cls, v: str) -> str:
        v = v.strip().lower()
        if v in ("stop", "x"):
            return "stop"
        return get_action(v).name  # ValueError lists the 12 actions


class EpisodeBody(_Body):
    subject: str = Field("standard", min_length=1, max_length=32,
                         description="'standard', 'standard-F', 'standard-M', a population id S0000.. or 'seed:N'")
    start: Literal["good", "poor", "here"] = Field("good", description="start condition; 'here' continues "
                                                                       "the current subject from the probe's pose")
    motion: Literal["still", "moderate"] = "still"
    seed: int = SEED


class RecordingStartBody(EpisodeBody):
    operator: str = Field(..., min_length=1, max_length=80, description="name of the person recording")
    notes: str = Field("", max_length=2000)
    split: Optional[Literal["train", "val", "test"]] = Field(
        None, description="dataset split (default: the subject's population split, 'train' for others)")


class RecordingSaveBody(_Body):
    notes: Optional[str] = Field(None, max_length=2000, description="replaces the notes given at start")


class ScanBody(EpisodeBody):
    policy: str = Field(..., min_length=1, max_length=64,
                        description="registered policy (GET /api/policies; its 'default' is the console's)")
    run: Optional[str] = Field(None, min_length=1, max_length=500,
                               description="run folder of a learned policy (written by `ultrahit train --out`; "
                                           "default: the console's model)")
    record: StrictBool = Field(False, description="record the scan into the dataset (saved when it ends)")
    operator: Optional[str] = Field(None, max_length=80)
    notes: str = Field("", max_length=2000)


class TrialBody(_Body):
    policy: str = Field(..., min_length=1, max_length=64, description="registered policy (GET /api/policies)")
    run: Optional[str] = Field(None, min_length=1, max_length=500,
                               description="run folder of a learned policy (written by `ultrahit train --out`; "
                                           "default: the console's model)")
    subjects: Optional[list[str]] = Field(None, min_length=1, max_length=1000,
                                          description="subject ids; or give a split")
    split: Optional[Literal["train", "val", "test"]] = None
    count: Optional[int] = Field(None, ge=1, le=1000, description="first N subjects of the split")
    # uniqueItems: documents the "listed twice" rule of _one_cohort (pydantic does not emit it).
    starts: list[Literal["good", "poor"]] = Field(default_factory=lambda: ["good"], min_length=1, max_length=2,
                                                  json_schema_extra={"uniqueItems": True})
    motions: list[Literal["still", "moderate"]] = Field(default_factory=lambda: ["still"], min_length=1,
                                                        max_length=2, json_schema_extra={"uniqueItems": True})
    repeats: int = Field(1, ge=1, le=20)
    seed: int = SEED
    cluster: Optional[str] = Field(None, max_length=300, pattern=ADDRESS_PATTERN,
                                   description="address of a Dask scheduler (tcp://HOST:8786) whose workers run "
                                               "the scans (docs/cluster.md); default: the console's own simulator")

    @model_validator(mode="after")
    def _one_cohort(self) -> "TrialBody":
        # A split beside explicit subjects (or a count without a split) would be silently
        # ignored, and a condition listed twice would run every scan twice (use repeats).
        if self.subjects is not None and (self.split is not None or self.count is not None):
            raise ValueError("give either subjects or a split (with an optional count), not both")
        if self.count is not None and self.split is None:
            raise ValueError("count needs a split (the first N subjects of it)")
        if self.subjects is None and self.split is None:
            raise ValueError("give the subjects: a list of ids, or a split (and optionally a count)")
        for name in ("starts", "motions"):
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise ValueError(f"{name} lists a condition twice ({values}); use repeats for more scans")
        return self


class EstopResetBody(_Body):
    # Only a JSON true resets (the document says so with const); the e-stop's own body is
    # free-form and has no model (server.api.routers.safety).
    confirm: StrictBool = Field(..., description="must be true: resetting the emergency stop is deliberate",
                                json_schema_extra={"const": True})

    @field_validator("confirm")
    @classmethod
    def _deliberate(cls, v: bool) -> bool:
        if v is not True:
            raise ValueError("must be true: resetting the emergency stop is a deliberate act")
        return v
