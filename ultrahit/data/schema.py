"""Feature schema of a demonstration dataset (the ``features`` block of LeRobot v3.0 ``info.json``).

A :class:`DatasetSchema` lists the per-frame features a caller records; the five standard
LeRobot features (``timestamp``, ``frame_index``, ``episode_index``, ``index``,
``task_index``) are added by the writer and never listed by callers. The schema is generic:
:func:`ultrasound_schema` gives this project's default, and :meth:`DatasetSchema.extended`
adds more features (e.g. a second image at another size).

Supported feature kinds:

* ``"image"``: ``uint8`` array ``[height, width, channels]`` with 1 (grayscale) or 3 (RGB)
  channels, stored losslessly as PNG bytes inside the data parquet files, the way Hugging
  Face ``datasets.Image`` stores images (struct ``{bytes: binary, path: string}``).
  Lossy video (LeRobot's ``"video"`` dtype) is deliberately not supported.
* numeric (``float32``, ``float64``, ``int64``, ``int32``, ``bool``): shape ``[1]`` (stored as a
  scalar column) or ``[n]`` (fixed-size list column). Float features may hold NaN, which
  means "not available" (e.g. a label an imported dataset lacks); statistics ignore NaN.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa

IMAGE_DTYPE = "image"
NUMERIC_DTYPES = ("float32", "float64", "int64", "int32", "bool")
IMAGE_AXIS_NAMES = ("height", "width", "channels")

# Action id stored on frames where no probe motion is commanded (the stop frame of a stage).
NO_ACTION = -1
NUM_ACTIONS = 12

ULTRASOUND_IMAGE_KEY = "observation.images.ultrasound"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
STATE_NAMES = (
    "probe_x", "probe_y", "probe_z",
    "probe_qw", "probe_qx", "probe_qy", "probe_qz",
    "force_x", "force_y", "force_z",
    "torque_x", "torque_y", "torque_z",
)
DISTANCE_NAMES = ("d1", "d2", "d3", "d4", "d5", "d6")
VIEW_SCORE_NAMES = ("bifurcation_score", "ica_longitudinal_score")
#: The privileged expert's decision variables (``label.expert_state``), in stored order: the
#: contact force (N) and decisions taken in the stage; stage 1: the success test (0/1) and the
#: errors to the transverse view of the CCA under the probe (lateral offset of the vessel in
#: the image, yaw, roll, pitch; distance past the bifurcation); stage 2: the success test, the
#: ICA-longitudinal score, the score the expert stops at for this subject, d1..d6 to the ICA
#: target view, and the score after easing / pressing 1 mm (NaN in stage 1).
EXPERT_STATE_NAMES = (
    "force_n", "stage_steps",
    "s1_reached", "s1_lateral_mm", "s1_yaw_deg", "s1_roll_deg", "s1_pitch_deg", "s1_past_bif_mm",
    "s2_reached", "s2_score", "s2_stop_score",
    "s2_dx_mm", "s2_dy_mm", "s2_dz_mm", "s2_roll_deg", "s2_pitch_deg", "s2_yaw_deg",
    "s2_score_up", "s2_score_down",
)
EXPERT_STATE_KEY = "label.expert_state"
#: The features a model fed the expert's state sees (``ultrahit.policies.expert_rule.state_features``):
#: each error scaled by the rule's tolerance, the stop tests, the focus gains. The privileged
#: decision-ceiling runs (``--preset state``) train on them in place of image features.
EXPERT_STATE_FEATURES = (
    "force", "stage_steps",
    "s1_reached", "s1_lateral", "s1_yaw", "s1_roll", "s1_pitch", "s1_past_bif",
    "s2_reached", "s2_score", "s2_stop_margin", "s2_stop_ready",
    "s2_dx", "s2_dy", "s2_dz", "s2_roll", "s2_pitch", "s2_yaw", "s2_yaw_rotate",
    "s2_focus_up", "s2_focus_down", "s2_focus_known",
)


class SchemaError(ValueError):
    """A schema, or a frame checked against it, is not valid."""


@dataclass(frozen=True)
class Feature:
    """One per-frame feature.

    Attributes:
        dtype: ``"image"`` or one of :data:`NUMERIC_DTYPES`.
        shape: ``(H, W, C)`` for images, ``(n,)`` for numeric features.
        names: axis names for images (``height, width, channels``), or one name per element
            of a numeric vector; ``None`` leaves elements unnamed.
        value_range: inclusive ``(low, high)`` bounds checked on every written frame
            (``None``: unchecked). Stored in ``info.json`` as an extra ``value_range`` key.
    """

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None
    value_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if self.names is not None:
            object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        if self.value_range is not None:
            lo, hi = (float(v) for v in self.value_range)
            if lo > hi:
                raise SchemaError(f"value_range low {lo} is above high {hi}")
            object.__setattr__(self, "value_range", (lo, hi))
        if any(s <= 0 for s in self.shape):
            raise SchemaError(f"shape {self.shape} must have positive sizes")
        if self.dtype == "video":
            raise SchemaError("dtype 'video' (lossy codec) is not supported; use 'image' (lossless PNG)")
        if self.dtype == IMAGE_DTYPE:
            if len(self.shape) != 3 or self.shape[2] not in (1, 3):
                raise SchemaError(f"image shape must be [height, width, 1 or 3], got {list(self.shape)}")
            if self.names is None:
                object.__setattr__(self, "names", IMAGE_AXIS_NAMES)
            elif self.names != IMAGE_AXIS_NAMES:
                raise SchemaError(f"image names must be {list(IMAGE_AXIS_NAMES)}, got {list(self.names)}")
            if self.value_range is not None:
                raise SchemaError("value_range is not allowed on image features")
        elif self.dtype in NUMERIC_DTYPES:
            if len(self.shape) != 1:
                raise SchemaError(f"numeric features must be 1-D ([n]); got shape {list(self.shape)}")
            if self.names is not None and len(self.names) != self.shape[0]:
                raise SchemaError(f"{len(self.names)} names given for shape {list(self.shape)}")
        else:
            raise SchemaError(f"dtype {self.dtype!r} is not supported; allowed: image, {', '.join(NUMERIC_DTYPES)}")

    @property
    def is_image(self) -> bool:
        """True for image features."""
        return self.dtype == IMAGE_DTYPE

    @property
    def numpy_dtype(self) -> np.dtype:
        """The numpy dtype of one decoded value (``uint8`` for images)."""
        return np.dtype(np.uint8) if self.is_image else np.dtype(self.dtype)

    def to_info(self) -> dict[str, Any]:
        """The ``info.json`` entry (``dtype``, ``shape``, ``names`` and, if set, ``value_range``)."""
        out: dict[str, Any] = {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "names": list(self.names) if self.names is not None else None,
        }
        if self.value_range is not None:
            out["value_range"] = list(self.value_range)
        return out

    @classmethod
    def from_info(cls, entry: Mapping[str, Any]) -> Feature:
        """Inverse of :meth:`to_info`."""
        vr = entry.get("value_range")
        return cls(
            dtype=str(entry["dtype"]),
            shape=tuple(entry["shape"]),
            names=tuple(entry["names"]) if entry.get("names") is not None else None,
            value_range=tuple(vr) if vr is not None else None,
        )

    def arrow_type(self) -> pa.DataType:
        """Arrow type of the column in the data parquet files (as Hugging Face datasets writes it)."""
        if self.is_image:
            return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        scalar = pa.from_numpy_dtype(np.dtype(self.dtype))
        return scalar if self.shape == (1,) else pa.list_(scalar, self.shape[0])

    def hf_feature(self) -> dict[str, Any]:
        """The Hugging Face ``datasets`` (>= 4) feature description stored in parquet metadata."""
        if self.is_image:
            return {"_type": "Image"}
        value = {"dtype": self.dtype, "_type": "Value"}
        if self.shape == (1,):
            return value
        return {"feature": value, "length": self.shape[0], "_type": "List"}


STANDARD_FEATURES: Mapping[str, Feature] = MappingProxyType({
    "timestamp": Feature("float32", (1,)),
    "frame_index": Feature("int64", (1,)),
    "episode_index": Feature("int64", (1,)),
    "index": Feature("int64", (1,)),
    "task_index": Feature("int64", (1,)),
})


@dataclass(frozen=True)
class DatasetSchema:
    """The caller-recorded features of a dataset, in column order.

    ``features`` must not contain the standard keys (see :data:`STANDARD_FEATURES`); names
    must not contain ``/`` (LeRobot uses it in episode-table column names).
    """

    features: Mapping[str, Feature] = field(default_factory=dict)

    def __post_init__(self) -> None:
        feats = dict(self.features)
        if not feats:
            raise SchemaError("a schema needs at least one feature")
        for key, ft in feats.items():
            if not isinstance(key, str) or not key:
                raise SchemaError(f"feature names must be non-empty strings, got {key!r}")
            if "/" in key:
                raise SchemaError(f"feature name {key!r} must not contain '/'")
            if key in STANDARD_FEATURES or key == "task":
                raise SchemaError(f"{key!r} is added by the writer; do not list it in the schema")
            if key.startswith("__"):
                raise SchemaError(f"feature names starting with '__' are reserved, got {key!r}")
            if not isinstance(ft, Feature):
                raise SchemaError(f"feature {key!r} must be a Feature, got {type(ft).__name__}")
        object.__setattr__(self, "features", MappingProxyType(feats))

    # -- views ---------------------------------------------------------------------------
    @property
    def image_keys(self) -> tuple[str, ...]:
        """Keys of image features, in order."""
        return tuple(k for k, f in self.features.items() if f.is_image)

    @property
    def numeric_keys(self) -> tuple[str, ...]:
        """Keys of numeric features, in order."""
        return tuple(k for k, f in self.features.items() if not f.is_image)

    def all_features(self) -> dict[str, Feature]:
        """Caller features followed by the standard features: the full column list."""
        return {**self.features, **STANDARD_FEATURES}

    def extended(self, more: Mapping[str, Feature]) -> DatasetSchema:
        """A new schema with ``more`` features added (or replaced, keeping their position)."""
        return DatasetSchema({**self.features, **more})

    def without(self, *keys: str) -> DatasetSchema:
        """A new schema without ``keys`` (each must exist)."""
        missing = [k for k in keys if k not in self.features]
        if missing:
            raise SchemaError(f"cannot remove unknown features {missing}; schema has {list(self.features)}")
        return DatasetSchema({k: f for k, f in self.features.items() if k not in keys})

    # -- (de)serialisation ---------------------------------------------------------------------
    def to_info_features(self) -> dict[str, dict[str, Any]]:
        """The ``features`` block of ``info.json`` (standard features included)."""
        return {k: f.to_info() for k, f in self.all_features().items()}

    @classmethod
    def from_info_features(cls, block: Mapping[str, Mapping[str, Any]]) -> DatasetSchema:
        """Inverse of :meth:`to_info_features` (standard features are dropped)."""
        return cls({k: Feature.from_info(v) for k, v in block.items() if k not in STANDARD_FEATURES})

    def arrow_schema(self) -> pa.Schema:
        """Arrow schema of a data parquet file, with the ``huggingface`` features metadata."""
        feats = self.all_features()
        hf = {"info": {"features": {k: f.hf_feature() for k, f in feats.items()}}}
        return pa.schema(
            [pa.field(k, f.arrow_type()) for k, f in feats.items()],
            metadata={"huggingface": json.dumps(hf)},
        )

    def differences(self, other: DatasetSchema) -> list[str]:
        """Human-readable differences between two schemas (empty when identical)."""
        out: list[str] = []
        for k in self.features:
            if k not in other.features:
                out.append(f"feature {k!r} only in the first schema")
        for k in other.features:
            if k not in self.features:
                out.append(f"feature {k!r} only in the second schema")
        for k in self.features:
            if k in other.features and self.features[k] != other.features[k]:
                out.append(f"feature {k!r}: {self.features[k].to_info()} vs {other.features[k].to_info()}")
        if not out and list(self.features) != list(other.features):
            out.append("same features in a different order")
        return out

    # -- frame validation ------------------------------------------------------------------
    def validate_frame(self, frame: Mapping[str, Any], extra_allowed: Iterable[str] = ()) -> dict[str, np.ndarray]:
        """Check one frame against the schema and return its values as numpy arrays.

        Images come back as ``uint8 [H, W, C]`` (a 2-D array is accepted for 1-channel
        images); numeric values as arrays of the feature's dtype and shape (a plain scalar is
        accepted for shape ``[1]``). Keys in ``extra_allowed`` are passed through untouched.

        Raises:
            SchemaError: naming every missing/unknown key, or the first bad value.
        """
        allowed_extra = set(extra_allowed)
        missing = [k for k in self.features if k not in frame]
        unknown = [k for k in frame if k not in self.features and k not in allowed_extra]
        if missing or unknown:
            parts = []
            if missing:
                parts.append(f"missing features {missing}")
            if unknown:
                parts.append(f"unknown keys {unknown}")
            raise SchemaError(
                f"frame does not match the schema: {'; '.join(parts)}. "
                f"Expected exactly {list(self.features)}"
                + (f" (optionally {sorted(allowed_extra)})" if allowed_extra else "")
            )
        out: dict[str, np.ndarray] = {}
        for key, ft in self.features.items():
            out[key] = _check_value(key, ft, frame[key])
        for key in allowed_extra:
            if key in frame:
                out[key] = frame[key]
        return out


def _check_value(key: str, ft: Feature, value: Any) -> np.ndarray:
    """Normalise and check one feature value (see :meth:`DatasetSchema.validate_frame`)."""
    if ft.is_image:
        arr = np.asarray(value)
        if arr.dtype != np.uint8:
            raise SchemaError(f"{key}: image must be uint8, got {arr.dtype} "
                              "(convert with np.clip(...).astype(np.uint8))")
        if arr.ndim == 2 and ft.shape[2] == 1:
            arr = arr[:, :, None]
        if arr.shape != ft.shape:
            raise SchemaError(f"{key}: image shape {list(arr.shape)} does not match schema {list(ft.shape)}")
        return np.ascontiguousarray(arr)
    arr = np.asarray(value)
    if arr.shape == () and ft.shape == (1,):
        arr = arr.reshape(1)
    if arr.shape != ft.shape:
        raise SchemaError(f"{key}: shape {list(arr.shape)} does not match schema {list(ft.shape)}")
    target = np.dtype(ft.dtype)
    if target.kind in "iu":
        if arr.dtype.kind == "b" or arr.dtype.kind not in "iu":
            if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
                pass  # integral floats (e.g. 2.0) are accepted for integer features
            else:
                raise SchemaError(f"{key}: expected integers ({ft.dtype}), got {arr.dtype} value {arr.tolist()}")
    elif target.kind == "f":
        if arr.dtype.kind not in "iuf":
            raise SchemaError(f"{key}: expected numbers ({ft.dtype}), got {arr.dtype}")
        if np.any(np.isinf(arr)):
            raise SchemaError(f"{key}: infinite values are not allowed (NaN means 'not available'): {arr.tolist()}")
    elif target.kind == "b" and arr.dtype.kind not in "bi":
        raise SchemaError(f"{key}: expected booleans, got {arr.dtype}")
    arr = arr.astype(target, copy=False)
    if ft.value_range is not None:
        lo, hi = ft.value_range
        finite = arr[~np.isnan(arr)] if target.kind == "f" else arr
        if finite.size and (finite.min() < lo or finite.max() > hi):
            raise SchemaError(f"{key}: value {arr.tolist()} outside the allowed range [{lo:g}, {hi:g}]")
    return arr


def ultrasound_schema(image_height: int = 256, image_width: int = 256) -> DatasetSchema:
    """This project's default scan schema.

    * ``observation.images.ultrasound``: grayscale B-mode ``uint8 [H, W, 1]`` (default 256x256).
    * ``observation.state``: ``float32 [13]`` probe position xyz (m), orientation quaternion
      wxyz, force xyz (N), torque xyz (N m), as reported in the environment observation.
    * ``action``: ``int64 [1]``, probe action 0..11, or :data:`NO_ACTION` (-1) on a stop frame.
    * ``label.stage`` (1 or 2), ``label.gate`` (0 routine / 1 corrective), ``label.stop``
      (1 = stage complete at this frame): ``int64 [1]``.
    * ``label.distances``: ``float32 [6]``, UltraBot's d1..d6 to the target pose.
    * ``label.view_scores``: ``float32 [2]``, stage-1 bifurcation score and stage-2 ICA
      longitudinal score.
    """
    return DatasetSchema({
        ULTRASOUND_IMAGE_KEY: Feature(IMAGE_DTYPE, (image_height, image_width, 1)),
        STATE_KEY: Feature("float32", (13,), STATE_NAMES),
        ACTION_KEY: Feature("int64", (1,), ("action_index",), value_range=(NO_ACTION, NUM_ACTIONS - 1)),
        "label.stage": Feature("int64", (1,), ("stage",), value_range=(1, 2)),
        "label.gate": Feature("int64", (1,), ("gate",), value_range=(0, 1)),
        "label.stop": Feature("int64", (1,), ("stop",), value_range=(0, 1)),
        "label.distances": Feature("float32", (6,), DISTANCE_NAMES),
        "label.view_scores": Feature("float32", (2,), VIEW_SCORE_NAMES),
    })


DEFAULT_SCHEMA = ultrasound_schema()

#: The expert's action label where it differs from the executed ``action`` (policy rollouts).
LABEL_ACTION_KEY = "label.action"


def rollout_schema(image_height: int = 256, image_width: int = 256) -> DatasetSchema:
    """The default schema plus ``label.action`` (``int64 [1]``, 0..11 or -1 on a stop label).

    In a policy rollout (DAgger) the executed ``action`` is the policy's (or, with the mixture,
    the expert's) and the labels ``label.gate`` / ``label.stop`` / ``label.action`` are what the
    privileged expert would have done at that frame. Training reads the action history from
    ``action`` (what happened) and the target from ``label.action``; an expert demonstration
    copied into such a dataset has ``label.action == action``.
    """
    return ultrasound_schema(image_height, image_width).extended({
        LABEL_ACTION_KEY: Feature("int64", (1,), ("expert_action_index",), value_range=(NO_ACTION, NUM_ACTIONS - 1)),
    })


def with_expert_state(schema: DatasetSchema) -> DatasetSchema:
    """``schema`` plus ``label.expert_state`` (``float32 [19]``, :data:`EXPERT_STATE_NAMES`): the
    privileged expert's decision variables at each frame, from which its labelling rule
    (``ultrahit.policies.expert_rule.decide``) recomputes the frame's expert label."""
    return schema.extended({EXPERT_STATE_KEY: Feature("float32", (len(EXPERT_STATE_NAMES),), EXPERT_STATE_NAMES)})
