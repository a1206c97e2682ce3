"""The privileged expert's decision as a pure function of a few named state variables.

The expert (:mod:`.expert`) looks at the ground truth only through the variables of
:data:`~ultrahit.data.schema.EXPERT_STATE_NAMES`: the contact force, the pose errors to the
transverse view of the CCA under the probe (stage 1) and to the ICA target view (stage 2), the
success tests, the view score and what the score would be after easing or pressing 1 mm. Its
rule, :func:`decide`, reads nothing else. Storing those variables with every recorded frame
(``label.expert_state``) therefore lets anyone recompute the expert's label from the dataset
alone, measure how well a learner could imitate it from exact state, and train image models to
predict the very quantities the expert acts on.

The human-like variability of a demonstrating expert (noisy estimates, hesitations, overshoots)
sits outside :func:`decide`: noise comes in through the ``noisy`` argument, applied to the
errors in a fixed order, and the follow-up motions are the expert's own bookkeeping.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from ..anatomy import Anatomy, transverse_view
from ..core.actions import STOP
from ..data.schema import EXPERT_STATE_FEATURES, EXPERT_STATE_NAMES
from ..env.scan_env import pose_error
from ..env.scoring import ViewScoring, score_view, stage_reached

MM = 1e-3
#: Indentation change (m) the expert weighs when it eases or presses for focus in stage 2.
FOCUS_STEP_M = 1e-3


@dataclass(frozen=True)
class RuleConfig:
    """The expert's tolerances (mm, degrees, newtons): what counts as on track."""

    force_band_n: tuple[float, float] = (2.0, 6.5)
    s1_lateral_tol_mm: float = 3.0  # CCA centre off the image centre line
    s1_yaw_tol_deg: float = 7.0  # image plane vs perpendicular to the CCA
    s1_tilt_tol_deg: float = 7.0  # beam vs skin normal
    s1_overshoot_mm: float = 5.0  # past the divider by more than this: back (scoring window ends at +6 mm)
    s2_offplane_tol_mm: float = 0.8  # ICA out of the image plane
    s2_inplane_tol_mm: float = 4.0  # ICA segment off the image centre, along the plane
    s2_tilt_tol_deg: float = 4.0
    s2_yaw_tol_deg: float = 3.0
    s2_rotate_first_deg: float = 25.0  # while further than this from the target yaw, just rotate
    max_stage2_steps: int = 150
    focus_gain: float = 0.05  # score rise that makes easing/pressing 1 mm worth it
    focus_force_margin_n: float = 0.7  # keep a press/ease one step (~0.7 N) inside the band
    fine_tolerance: float = 0.25  # largest normalised error at which an aligned probe stops


@dataclass(frozen=True)
class Choice:
    """What the rule decides: an action (or ``STOP``), why, and whether a demonstrating expert
    may vary it (overshoot, hesitation): only the plain tracking corrections and routine steps."""

    action: str
    note: str = ""
    varies: bool = True


def _argmax_abs(errs: Mapping[str, float]) -> tuple[str, float]:
    k = max(errs, key=lambda n: abs(errs[n]))
    return k, errs[k]


def _same(v: float) -> float:
    return v


def decide(state: Mapping[str, float], stage: int, cfg: RuleConfig = RuleConfig(),
           noisy: Callable[[float], float] = _same) -> Choice:
    """The expert's decision from its state variables (names of ``EXPERT_STATE_NAMES``).

    ``noisy`` perturbs each error estimate before it is compared with its tolerance (the
    demonstrating expert's variability); it is called in a fixed order so that a seeded expert
    reproduces its scans. The default (no noise) is the deterministic labelling rule.
    """
    lo, hi = cfg.force_band_n
    force = float(state["force_n"])
    if force < lo:
        return Choice("down", "force", varies=False)
    if force > hi:
        return Choice("up", "force", varies=False)
    if stage == 1:
        return _stage1(state, cfg, noisy)
    return _stage2(state, cfg, noisy, force)


def _stage1(s: Mapping[str, float], c: RuleConfig, noisy: Callable[[float], float]) -> Choice:
    if s["s1_reached"] >= 0.5:
        return Choice(STOP, "bifurcation on screen", varies=False)
    if s["s1_past_bif_mm"] > c.s1_overshoot_mm:
        return Choice("back")
    norm = {
        "lateral": noisy(s["s1_lateral_mm"]) / c.s1_lateral_tol_mm,
        "yaw": noisy(s["s1_yaw_deg"]) / c.s1_yaw_tol_deg,
        "roll": noisy(s["s1_roll_deg"]) / c.s1_tilt_tol_deg,
        "pitch": noisy(s["s1_pitch_deg"]) / c.s1_tilt_tol_deg,
    }
    k, v = _argmax_abs(norm)
    if abs(v) <= 1.0:
        return Choice("forward")
    return Choice({"lateral": ("right", "left"), "yaw": ("yaw+", "yaw-"), "roll": ("roll+", "roll-"),
                   "pitch": ("pitch+", "pitch-")}[k][0 if v > 0 else 1])


def _stage2(s: Mapping[str, float], c: RuleConfig, noisy: Callable[[float], float], force: float) -> Choice:
    reached = s["s2_reached"] >= 0.5
    if reached and (s["s2_score"] >= s["s2_stop_score"] or s["stage_steps"] > c.max_stage2_steps):
        return Choice(STOP, "ICA longitudinal view", varies=False)
    yaw = noisy(s["s2_yaw_deg"])
    if yaw > c.s2_rotate_first_deg:
        return Choice("yaw+")
    norm = {
        "x": noisy(s["s2_dx_mm"]) / c.s2_offplane_tol_mm,
        "y": noisy(s["s2_dy_mm"]) / c.s2_inplane_tol_mm,
        "roll": noisy(s["s2_roll_deg"]) / c.s2_tilt_tol_deg,
        "pitch": noisy(s["s2_pitch_deg"]) / c.s2_tilt_tol_deg,
        "yaw": yaw / c.s2_yaw_tol_deg,
    }
    k, v = _argmax_abs(norm)
    if abs(v) <= 1.0:
        lo, hi = c.force_band_n
        m = c.focus_force_margin_n
        for action, allowed in (("up", force > lo + m), ("down", force < hi - m)):
            if allowed and s[f"s2_score_{action}"] > s["s2_score"] + c.focus_gain:
                return Choice(action, "pressure for focus", varies=False)
        # Everything within tolerance but the score is not there yet: tighten on the largest
        # remaining error (fine adjustment), or stop on an aligned view that passes.
        if abs(v) < c.fine_tolerance:
            if reached:
                return Choice(STOP, "aligned", varies=False)
            return Choice("yaw+" if yaw > 0 else "yaw-")
    return Choice({"x": ("forward", "back"), "y": ("right", "left"), "roll": ("roll+", "roll-"),
                   "pitch": ("pitch+", "pitch-"), "yaw": ("yaw+", "yaw-")}[k][0 if v > 0 else 1])


class StateReader:
    """Reads the expert's state variables off the simulator for one subject.

    Built at the expert's reset: it holds the ICA target view of the subject and the stop score
    the expert aims for (nearly the best reachable view, never below the success test).
    """

    def __init__(self, anat: Anatomy, scoring: ViewScoring | None = None, stage2_stop: float = 0.7):
        from ..env.scoring import ica_target_view
        self.anat = anat
        self.scoring = scoring or ViewScoring()
        self.target2 = ica_target_view(anat, self.scoring)
        best = score_view(anat, self.target2, self.scoring).stage2
        self.stop_score = max(0.62, min(stage2_stop, best - 0.05))

    def stage1_errors(self, T: np.ndarray) -> dict[str, float]:
        """Errors to the transverse view of the CCA point under the current image plane."""
        anat = self.anat
        cca = anat.vessels["CCA"]
        local = (cca.centerline - T[:3, 3]) @ T[:3, :3]
        i = int(np.argmin(np.abs(local[:, 0]) + 10.0 * (local[:, 2] < 0)))
        ahead = min(cca.length, cca.s[i] + 0.002)
        e = pose_error(T, transverse_view(anat, cca.point_at(ahead)))
        # Lateral offset of the vessel in the image, not of the reference pose (the beam may
        # be tilted): a sonographer centres what they see.
        return {"s1_lateral_mm": float(local[i, 1] / MM), "s1_yaw_deg": float(e[5]), "s1_roll_deg": float(e[3]),
                "s1_pitch_deg": float(e[4]),
                "s1_past_bif_mm": float(-(np.dot(T[:3, 0], anat.bifurcation - T[:3, 3]))
                                        - anat.lumen_separation()) / MM}

    def focus_scores(self, T: np.ndarray) -> dict[str, float]:
        """The stage-2 score after easing (``up``) or pressing (``down``) the probe 1 mm along
        the beam: the vessel's depth in the image follows the compression."""
        out = {}
        for action, sign in (("up", -1.0), ("down", 1.0)):
            Tm = T.copy()
            Tm[:3, 3] += sign * FOCUS_STEP_M * T[:3, 2]  # the beam axis points into the patient
            out[f"s2_score_{action}"] = float(score_view(self.anat, Tm, self.scoring).stage2)
        return out

    def read(self, info: Mapping[str, Any], stage: int, stage_steps: int) -> dict[str, float]:
        """Every variable of ``EXPERT_STATE_NAMES`` at this decision. The focus scores cost two
        view scorings and matter only in stage 2; in stage 1 they are NaN."""
        T = np.asarray(info["T_patient_probe"], dtype=np.float64)
        e2 = pose_error(T, self.target2)
        state = {"force_n": float(info["contact_force_n"]), "stage_steps": float(stage_steps),
                 "s1_reached": float(stage_reached(info, 1)), **self.stage1_errors(T),
                 "s2_reached": float(stage_reached(info, 2)), "s2_score": float(info["scores"]["stage2"]),
                 "s2_stop_score": float(self.stop_score),
                 **dict(zip(("s2_dx_mm", "s2_dy_mm", "s2_dz_mm", "s2_roll_deg", "s2_pitch_deg", "s2_yaw_deg"),
                            map(float, e2)))}
        state.update(self.focus_scores(T) if stage == 2 else {"s2_score_up": math.nan, "s2_score_down": math.nan})
        return state


def state_vector(state: Mapping[str, float]) -> np.ndarray:
    """The variables in ``EXPERT_STATE_NAMES`` order, as stored in ``label.expert_state``."""
    return np.array([state[n] for n in EXPERT_STATE_NAMES], dtype=np.float32)


def state_from_vector(vec: np.ndarray) -> dict[str, float]:
    """The inverse of :func:`state_vector` (a stored ``label.expert_state`` row)."""
    vec = np.asarray(vec, dtype=np.float64).reshape(-1)
    if vec.shape[0] != len(EXPERT_STATE_NAMES):
        raise ValueError(f"an expert state has {len(EXPERT_STATE_NAMES)} values ({', '.join(EXPERT_STATE_NAMES)}), "
                         f"got {vec.shape[0]}")
    return dict(zip(EXPERT_STATE_NAMES, map(float, vec)))


def state_features(vectors: np.ndarray, cfg: RuleConfig = RuleConfig()) -> np.ndarray:
    """``label.expert_state`` rows ``[N, 19]`` -> the features of ``EXPERT_STATE_FEATURES``
    ``[N, 22]`` (float32) that the privileged decision-ceiling models see.

    Each error is divided by the rule's tolerance for it and passed through ``asinh``: monotone,
    so the rule's "which error is largest" survives, about linear around the tolerance (where
    the rule's thresholds lie) and compressed far from it (a probe 40 mm off the ICA must not
    saturate a small network). The stop tests are given as the rule reads them (reached, the
    score's margin over the stop score, both at once), and the focus gains as the rise of the
    score after easing / pressing over the rule's ``focus_gain``; NaN there (stage 1) becomes 0
    with a flag saying so.
    """
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != len(EXPERT_STATE_NAMES):
        raise ValueError(f"expert states must be [N, {len(EXPERT_STATE_NAMES)}] ({', '.join(EXPERT_STATE_NAMES)}), "
                         f"got shape {list(v.shape)}")
    s = {n: v[:, i] for i, n in enumerate(EXPERT_STATE_NAMES)}
    lo, hi = cfg.force_band_n
    margin = s["s2_score"] - s["s2_stop_score"]
    up, down = s["s2_score_up"] - s["s2_score"], s["s2_score_down"] - s["s2_score"]
    known = np.isfinite(up) & np.isfinite(down)
    f = {
        "force": (s["force_n"] - (lo + hi) / 2) / ((hi - lo) / 2),
        "stage_steps": s["stage_steps"] / cfg.max_stage2_steps,
        "s1_reached": s["s1_reached"],
        "s1_lateral": np.arcsinh(s["s1_lateral_mm"] / cfg.s1_lateral_tol_mm),
        "s1_yaw": np.arcsinh(s["s1_yaw_deg"] / cfg.s1_yaw_tol_deg),
        "s1_roll": np.arcsinh(s["s1_roll_deg"] / cfg.s1_tilt_tol_deg),
        "s1_pitch": np.arcsinh(s["s1_pitch_deg"] / cfg.s1_tilt_tol_deg),
        "s1_past_bif": np.arcsinh(s["s1_past_bif_mm"] / cfg.s1_overshoot_mm),
        "s2_reached": s["s2_reached"],
        "s2_score": s["s2_score"],
        "s2_stop_margin": np.arcsinh(margin / cfg.focus_gain),
        "s2_stop_ready": ((s["s2_reached"] >= 0.5) & (margin >= 0)).astype(np.float64),
        "s2_dx": np.arcsinh(s["s2_dx_mm"] / cfg.s2_offplane_tol_mm),
        "s2_dy": np.arcsinh(s["s2_dy_mm"] / cfg.s2_inplane_tol_mm),
        "s2_dz": np.arcsinh(s["s2_dz_mm"] / cfg.s2_inplane_tol_mm),
        "s2_roll": np.arcsinh(s["s2_roll_deg"] / cfg.s2_tilt_tol_deg),
        "s2_pitch": np.arcsinh(s["s2_pitch_deg"] / cfg.s2_tilt_tol_deg),
        "s2_yaw": np.arcsinh(s["s2_yaw_deg"] / cfg.s2_yaw_tol_deg),
        "s2_yaw_rotate": np.arcsinh((s["s2_yaw_deg"] - cfg.s2_rotate_first_deg) / cfg.s2_yaw_tol_deg),
        "s2_focus_up": np.where(known, np.arcsinh(np.nan_to_num(up) / cfg.focus_gain), 0.0),
        "s2_focus_down": np.where(known, np.arcsinh(np.nan_to_num(down) / cfg.focus_gain), 0.0),
        "s2_focus_known": known.astype(np.float64),
    }
    out = np.stack([f[n] for n in EXPERT_STATE_FEATURES], axis=1)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


#: Per stage, the features of the other stage's errors: a perception pre-trained by ``ultrahit
#: pretrain`` learns each stage's targets on that stage's frames only, so on a stage-1 frame its
#: stage-2 estimates (and the reverse) are untrained extrapolations. ``s2_focus_known`` is the
#: stage itself, measured by the policy, and stays.
OTHER_STAGE_FEATURES: dict[int, tuple[str, ...]] = {
    s: tuple(n for n in EXPERT_STATE_FEATURES if n.startswith(f"s{3 - s}_") and n != "s2_focus_known")
    for s in (1, 2)}


def mask_other_stage(features: np.ndarray, stage: int | np.ndarray) -> np.ndarray:
    """State features ``[N, F]`` (or one row ``[F]``) with the other stage's features set to 0:
    ``stage`` is the stage of every row (an int, or one per row). What a run trained with the
    ``stage_features`` option sees, in training and at run time alike. Returns a new array."""
    f = np.array(features, dtype=np.float32, copy=True)
    rows = f[None] if f.ndim == 1 else f
    if rows.ndim != 2 or rows.shape[1] != len(EXPERT_STATE_FEATURES):
        raise ValueError(f"state features must be [N, {len(EXPERT_STATE_FEATURES)}], got shape {list(f.shape)}")
    st = np.broadcast_to(np.asarray(stage), (len(rows),))
    if not np.isin(st, (1, 2)).all():
        raise ValueError(f"stage must be 1 or 2 for every row, got {sorted(set(np.asarray(st).tolist()))}")
    for s, names in OTHER_STAGE_FEATURES.items():
        cols = [EXPERT_STATE_FEATURES.index(n) for n in names]
        rows[np.ix_(st == s, cols)] = 0.0
    return f
