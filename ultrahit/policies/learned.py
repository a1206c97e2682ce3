"""The learned runtime policies: UltraHiT drives the probe from the image and its own actions.

* ``ultrahit``: the paper's hierarchy with the run's window ``T`` (5). At each decision the
  Stop Model of the current stage says "stop", else the Corrective Gate chooses between the
  routine action of the Standardized Path Executor (Forward in stage 1, +Yaw in stage 2) and
  the Adaptive Corrector's argmax.
* ``ultrahit-single``: the same with ``T = 1`` (the paper's "Hier, single-frame").
* ``e2e-single``: the UltraBot-style baseline, one frame -> 12 motions + stop.

None of them is privileged: they never read ``info`` (nor the anatomy in the reset context)
and need only ``obs["image"]`` (they also use, when present, what a real arm has: the wrist
F/T sensor for the force guard, the probe pose and the scan clock for the revisit). The
stage is tracked from the policy's own stop decisions (a console that hands over mid-scan
passes ``context["stage"]`` at reset). Each new frame is preprocessed as in training and
encoded once per encoder; the small heads then run over the cached features of the window
(:class:`~ultrahit.policies.learned_history.FeatureHistory`).

``Decision.extras`` carries what the console shows: ``stage``, ``stop_prob``, ``gate_prob``
("corrective"), ``corrector_top`` (the corrector's ``top_k`` ``[name, probability]``; both
``None`` when not evaluated), ``T`` and ``infer_ms`` (this decision's inference time).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ..models import E2E_STOP_CLASS as E2E_STOP
from ..robot.actions import ACTIONS, ROUTINE, STOP, get_action
from .base import Decision
from .learned_history import FeatureHistory
from .learned_revisit import Revisit
from .learned_settle import Settle
from .learned_run import LoadedRun, RunFolderError, load_run
from .rule_based import OPPOSITE

__all__ = ["E2ESinglePolicy", "LearnedPolicyConfig", "UltraHiTPolicy", "UltraHiTSinglePolicy"]

FORCE_BAND_N = (2.0, 6.5)  # the expert's comfortable contact-force band (N), kept by the force guard
FORCE_STEP_N = 0.7  # contact force change of one 1 mm press or ease on the simulated neck (~0.65 N)
LOOP_WINDOW = 6  # motions inspected by the loop escape (the evaluation's motion loop is 3 reversals)
STOP_THRESHOLD_S2 = 0.3  # the stage-2 Stop Model threshold (chosen on val closed loop)
LOOP_ESCAPE_STEPS = 6  # decisions the dithering axis stays suppressed (6 and 12 measured alike)
REVISIT_AFTER_S = 120.0  # scan time after which a stage 2 without a stop returns to its best view
REVISIT_MAX_STEPS = 80  # motions the return may take

@dataclass(frozen=True)
class LearnedPolicyConfig:
    """How a learned policy is loaded and decides.

    Attributes:
        run: run folder written by ``ultrahit train`` (``None``: the shipped default,
            ``models/ultrahit-cpu/`` or ``$ULTRAHIT_MODEL``).
        seq_len: window ``T`` of the gate and corrector (``None``: the run's, else 5).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        threads: torch CPU threads for inference (process-wide ``torch.set_num_threads``;
            ``None`` leaves it as it is). 1 by default: the console runs inference beside the
            1 kHz simulation thread, and one decision is cheap on one core.
        precision: ``fp32``, ``bf16`` or ``fp16`` (CUDA only).
        stop_threshold: stop when the Stop Model's probability reaches it (0.5 = its argmax).
        stop_threshold_s2: the same in stage 2 (``None``: ``stop_threshold``). The stage-2 stop
            decides Final-ICA, and a Stop Model trained on expert scans is under-confident on
            the good views a policy reaches its own way (measured: 0.01-0.49 on views the
            expert stops on). Chosen on val closed loop with the DAgger round-4 model and the
            loop escape, 96 scans: 0.3 -> 44 Final-ICA, 0.5 -> 39; 0.2 stops too early
            (16/32 vs 19/32 at 0.3).
        stop_consecutive_s2: in stage 2, stop only once the Stop Model's probability has reached
            its threshold on this many decisions in a row (force-guard decisions, where the Stop
            Model is not asked, neither count nor break the run). 1: the paper's single-frame stop.
            ``None`` (default): the run's own (``run.json`` ``runtime``, where ``ultrahit
            stop-refit`` records the value it chose with its head), else 1.
        gate_threshold: corrective when the gate's probability reaches it (0.5 = its argmax).
        top_k: corrector actions reported for display.
        evaluate_all: run every head at every decision (the gate and corrector even when the
            Stop Model stops, the corrector even on routine steps) so the console can always
            show them; the decision is the same, only slower.
        force_band_n: contact-force guard. When the probe's axial force read by the wrist F/T
            sensor (``-obs["force_torque"][2]``, a sensor the real robot has) leaves this band,
            the policy presses (``down``) or eases (``up``) one step before anything else,
            which is what the expert's demonstrations do. The B-mode image barely shows the
            force, so a model that must infer it from the image answers such states at random
            (measured: up/down oscillations until the timeout). Within the band, a learned
            press (ease) less than one step below the top (above the bottom) is vetoed in favour
            of the model's next choice. ``None``: the paper's image-only policy.
        reversal_margin: direction-reversal hysteresis of the Adaptive Corrector: a motion that
            undoes the previous one is taken only when the corrector prefers it to repeating
            that motion by at least this probability margin. ``None`` (default): the paper's
            plain argmax; on the DAgger val check it only widened the loops (12/32 vs 13/32).
        loop_escape_steps: motion-loop escape. When the stage's last ``LOOP_WINDOW`` motions
            all lie on one axis and reverse at least twice (Pitch+/Pitch-/Pitch+...: the
            corrector cannot tell the sign of an error the image shows symmetrically, such as
            a tilt in the transverse view or an off-plane offset in the longitudinal one), the
            corrector's choices on that axis are replaced by the routine action for this many
            decisions. ``None``: off (the paper). Measured on the DAgger round-4 model's val
            check (32 scans): Final-ICA 16 vs 13, Pass-ICA 27 vs 22, timeouts 7 vs 15,
            corrections 60 vs 118 per scan; routing to the corrector's best off-axis action
            instead did worse (15, 10 timeouts).
        revisit_after_s: return to the best view (:mod:`.learned_revisit`). Once this many
            seconds of scan time (``obs["time"]``, counted from the policy's first observation
            of the scan) have passed in stage 2 without a stop, the ``ultrahit`` policies steer
            the probe back to the pose (``obs["pose"]``, the arm's own kinematics) at which the
            stage-2 Stop Model's probability was highest and stop there. ``None``: off (the
            paper). Measured on the shipped model's val check (32 scans; off: 17 Final-ICA):
            150 s with at most 40 motions back 18, 120 s with at most 80 (about 60 s of the
            environment's 180 s timeout) 21.
        revisit_max_steps: motions the return may take; then the policy stops where it is.
        settle_max_steps: when the stage-2 stop rule fires, first search the neighbouring
            views for a higher P(stop) with at most this many probe motions
            (:mod:`.learned_settle`). ``None`` (default): off. Measured on 96 val scans of the
            shipped model it loses good views: 20 motions 47 Final-ICA vs 54 off (2 gained, 9 lost).
        settle_margin: the rise of P(stop) a settle motion must bring to be kept.
    """

    run: str | os.PathLike[str] | None = None
    seq_len: int | None = None
    device: str = "auto"
    threads: int | None = 1
    precision: str = "fp32"
    stop_threshold: float = 0.5
    stop_threshold_s2: float | None = STOP_THRESHOLD_S2
    stop_consecutive_s2: int | None = None
    gate_threshold: float = 0.5
    top_k: int = 3
    evaluate_all: bool = False
    force_band_n: tuple[float, float] | None = FORCE_BAND_N
    reversal_margin: float | None = None
    loop_escape_steps: int | None = LOOP_ESCAPE_STEPS
    revisit_after_s: float | None = REVISIT_AFTER_S
    revisit_max_steps: int = REVISIT_MAX_STEPS
    settle_max_steps: int | None = None
    settle_margin: float = 0.0

    def __post_init__(self) -> None:
        if self.force_band_n is not None:
            lo, hi = self.force_band_n
            if not 0.0 <= lo < hi <= 12.0:
                raise ValueError(f"force_band_n must be (low, high) N with 0 <= low < high <= 12, got {self.force_band_n!r}")
        for name in ("stop_threshold", "stop_threshold_s2", "gate_threshold"):
            v = getattr(self, name)
            if v is None and name == "stop_threshold_s2":
                continue
            if not 0.0 < v <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {v!r}")
        if self.reversal_margin is not None and not 0.0 <= self.reversal_margin < 1.0:
            raise ValueError(f"reversal_margin must be in [0, 1) (or None), got {self.reversal_margin!r}")
        if self.loop_escape_steps is not None and not 1 <= self.loop_escape_steps <= 50:
            raise ValueError(f"loop_escape_steps must be in 1..50 (or None), got {self.loop_escape_steps!r}")
        r = self.revisit_after_s
        if r is not None and not (isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 < r <= 3600.0):
            raise ValueError(f"revisit_after_s must be seconds in (0, 3600] (or None: off), got {r!r}")
        m = self.revisit_max_steps
        if not isinstance(m, int) or isinstance(m, bool) or not 1 <= m <= 500:
            raise ValueError(f"revisit_max_steps must be an integer in 1..500, got {m!r}")
        n = self.settle_max_steps
        if n is not None and (not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 100):
            raise ValueError(f"settle_max_steps must be an integer in 1..100 (or None: off), got {n!r}")
        if not 0.0 <= self.settle_margin < 1.0:
            raise ValueError(f"settle_margin must be in [0, 1), got {self.settle_margin!r}")
        k = self.stop_consecutive_s2
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 10):
            raise ValueError(f"stop_consecutive_s2 must be an integer in 1..10 (or None: the run's), got {k!r}")
        if not 1 <= self.top_k <= 12:
            raise ValueError(f"top_k must be in 1..12, got {self.top_k!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be at least 1 (or None), got {self.threads!r}")

    def decision_options(self) -> dict[str, Any]:
        """The fields that change what the policy decides (not where or how fast it runs): a
        Table-I folder records them, so scans of differently configured policies never mix."""
        settle = {} if self.settle_max_steps is None else {  # only when on: older folders stay resumable
            "settle_max_steps": self.settle_max_steps, "settle_margin": self.settle_margin}
        return {**settle, "seq_len": self.seq_len, "precision": self.precision, "stop_threshold": self.stop_threshold,
                "stop_threshold_s2": self.stop_threshold_s2, "stop_consecutive_s2": self.stop_consecutive_s2,
                "gate_threshold": self.gate_threshold,
                "force_band_n": None if self.force_band_n is None else list(self.force_band_n),
                "reversal_margin": self.reversal_margin, "loop_escape_steps": self.loop_escape_steps,
                "revisit_after_s": self.revisit_after_s, "revisit_max_steps": self.revisit_max_steps}


def _top(probs: torch.Tensor, k: int) -> list[list[Any]]:
    p, i = probs.float().topk(k)
    return [[ACTIONS[int(j)].name, round(float(q), 4)] for q, j in zip(p, i)]


class _LearnedBase:
    """Loading, stage tracking and the observation check shared by the learned policies."""

    name = ""
    description = ""
    privileged = False
    _kind = "hierarchy"

    def __init__(self, config: LearnedPolicyConfig | None = None, **kwargs: Any) -> None:
        cfg = config or LearnedPolicyConfig()
        self.config = replace(cfg, **kwargs) if kwargs else cfg
        if self.config.threads is not None:
            torch.set_num_threads(self.config.threads)
        self.models: LoadedRun = load_run(self.config.run, self._kind, self._seq_len(), self.config.device,
                                          self.config.precision)
        self.history = FeatureHistory(self.models.seq_len, self.models.encoders, self.models.device,
                                      self.models.dtype)
        k = self.config.stop_consecutive_s2
        self.stop_consecutive_s2: int = k if k is not None else int(self.models.runtime.get("stop_consecutive_s2", 1))
        self.reset()

    def _seq_len(self) -> int | None:
        return self.config.seq_len

    def reset(self, context: dict[str, Any] | None = None) -> None:
        """Start a scan: empty history, stage 1 (or ``context["stage"]`` when handed over mid-scan)."""
        stage = int((context or {}).get("stage", 1))
        if stage not in (1, 2):
            raise ValueError(f"context['stage'] must be 1 or 2, got {stage!r}")
        self.stage, self.finished, self.decisions = stage, False, 0
        self.history.reset()
        self._last = None
        self._motions: list[str] = []  # this stage's last LOOP_WINDOW executed motions
        self._escape: tuple[frozenset[str], int] | None = None  # (axis, until decision number)
        self._stop_run = 0  # decisions in a row at which the Stop Model reached its threshold
        after = self.config.revisit_after_s
        self._revisit = Revisit(after, self.config.revisit_max_steps) if after is not None else None
        n = self.config.settle_max_steps
        self._settle = Settle(n, self.config.settle_margin) if n is not None else None
        self._t_start: float | None = None  # scan clock at the first observation of this scan
        self._obs: dict[str, Any] = {}

    def _push(self, obs: dict[str, Any]) -> None:
        img = obs.get("image") if isinstance(obs, dict) else None
        if img is None:
            raise ValueError("a learned policy needs obs['image'] (an environment with render=True)")
        want = self.models.source_size
        shape = tuple(np.shape(img))[:2]
        if want is not None and shape != tuple(want):
            raise RunFolderError(f"the run {self.models.root} was trained on {want[0]}x{want[1]} images, "
                                 f"this observation is {shape[0]}x{shape[1]}")
        self.history.push(img)
        self._obs = obs
        t = obs.get("time")
        if t is not None and self._t_start is None:
            self._t_start = float(t)

    def _stage_done(self) -> None:
        """After this policy's own stop: stage 2 begins with an empty history, or the scan ends."""
        if self.stage == 1:
            self.stage = 2
        else:
            self.finished = True
        self.history.reset()
        self._stop_run = 0
        if self._revisit is not None:
            self._revisit.reset()
        if self._settle is not None:
            self._settle.reset()

    def _decision(self, action: str, gate: int | None, note: str, t0: float, **extras: Any) -> Decision:
        self.decisions += 1
        extras.update(stage=self.stage, T=self.models.seq_len, infer_ms=round((time.perf_counter() - t0) * 1e3, 3))
        self._apply(action)
        return Decision(action, gate=gate, note=note, extras=extras)

    def _apply(self, action: str) -> None:
        """Record ``action`` as taken after the newest frame (a stop also ends the stage), keeping
        what :meth:`override_last` needs to take it back."""
        self._last = (action, self.stage, self.finished, self.history.snapshot(), self._motions, self._escape)
        if action == STOP:
            self.history.set_action(None)
            self._stage_done()
            self._motions, self._escape = [], None
        else:
            self.history.set_action(get_action(action).index)
            self._motions = (self._motions + [action])[-LOOP_WINDOW:]

    def override_last(self, action: str) -> None:
        """The action executed after the last decision was ``action``, not the policy's own (mixed
        control, e.g. DAgger's beta-mixture with the expert): rewrite the history and the stage
        so that the next decision sees what really happened, exactly as if it had decided it."""
        last = getattr(self, "_last", None)
        if last is None:
            raise RuntimeError("override_last() needs a decision first (call act())")
        if action != STOP:
            get_action(action)  # a clear error on an unknown name
        if action == last[0]:
            return
        _, self.stage, self.finished, snap, self._motions, self._escape = last
        self.history.restore(snap)
        self._apply(action)

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision:  # noqa: ARG002
        """One decision from ``obs["image"]`` alone (``info`` is never read)."""
        t0 = time.perf_counter()
        if self.finished:
            return Decision(STOP, gate=None, note="scan complete",
                            extras={"stage": self.stage, "T": self.models.seq_len, "infer_ms": 0.0})
        self._push(obs)
        guard = self._force_guard(obs)
        if guard is not None:
            return self._decision(guard, 1, "force guard", t0, stop_prob=None, gate_prob=None, corrector_top=None,
                                  force_guard=True)
        with torch.inference_mode():
            return self._decide(t0)

    def _force_guard(self, obs: dict[str, Any]) -> str | None:
        """``down`` / ``up`` when the F/T sensor's axial force is outside ``force_band_n``."""
        band, ft = self.config.force_band_n, obs.get("force_torque")
        self._force = None
        if band is None or ft is None:
            return None
        self._force = force = -float(np.asarray(ft, dtype=float)[2])  # the sensor's z points out of the patient
        if force < band[0]:
            return "down"
        if force > band[1]:
            return "up"
        return None

    def _allowed(self, action: str) -> bool:
        """False for a press (ease) that would take the force past the band's top (bottom):
        within one step's force (FORCE_STEP_N) of the edge. Without this veto the guard and
        a model that presses from the image alternate up/down until the timeout (measured)."""
        band, force = self.config.force_band_n, getattr(self, "_force", None)
        if band is None or force is None:
            return True
        if action == "down":
            return force < band[1] - FORCE_STEP_N
        if action == "up":
            return force > band[0] + FORCE_STEP_N
        return True

    def _first_allowed(self, ranked: list[str]) -> str:
        """The best-ranked action the force veto allows (the routine action if none is)."""
        return next((a for a in ranked if self._allowed(a)), ROUTINE[self.stage])

    def _hold_direction(self, ranked: list[str], probs: torch.Tensor) -> str:
        """The reversal hysteresis (``reversal_margin``): ``ranked[0]``, or the previous motion
        when ``ranked[0]`` undoes it without beating it by the margin."""
        margin, prev = self.config.reversal_margin, (self._motions[-1] if self._motions else None)
        top = ranked[0]
        if margin is None or prev is None or OPPOSITE.get(prev) != top:
            return top
        p = {ACTIONS[int(j)].name: float(q) for j, q in enumerate(probs.float())}
        return prev if p[top] - p.get(prev, 0.0) < margin else top

    def _escaping(self, action: str) -> bool:
        """True when ``action`` lies on an axis the loop escape currently suppresses (which it
        starts when the stage's last LOOP_WINDOW motions dither on one axis)."""
        k = self.config.loop_escape_steps
        if k is None:
            return False
        if self._escape is not None and self.decisions >= self._escape[1]:
            self._escape = None
        recent = self._motions
        if self._escape is None and len(recent) == LOOP_WINDOW:
            axis = {recent[0], OPPOSITE.get(recent[0], recent[0])}
            reversals = sum(1 for a, b in zip(recent, recent[1:]) if a != b)
            if set(recent) <= axis and reversals >= 2:
                self._escape = (frozenset(axis), self.decisions + k)
        return self._escape is not None and action in self._escape[0]

    def _decide(self, t0: float) -> Decision:
        raise NotImplementedError


class UltraHiTPolicy(_LearnedBase):
    """The paper's hierarchy: Stop Model -> Corrective Gate -> routine or Adaptive Corrector."""

    name = "ultrahit"
    description = "UltraHiT (learned): Stop Model, Corrective Gate, routine path or Adaptive Corrector; T from the run"

    def stop_threshold(self) -> float:
        """The Stop Model's threshold in the current stage."""
        c = self.config
        return c.stop_threshold if self.stage == 1 or c.stop_threshold_s2 is None else c.stop_threshold_s2

    def _stage_tensor(self) -> torch.Tensor:
        return torch.tensor([self.stage], device=self.models.device)

    def stop_prob(self) -> float:
        """The Stop Model's probability that the current stage is complete (newest frame); in
        stage 2 the run's own stage-2 Stop Model where it has one (``stop_s2``)."""
        m = self.models
        name, model = ("stop_s2", m.stop_s2) if self.stage == 2 and m.stop_s2 is not None else ("stop", m.stop)
        f = self.history.features(m.encoder_keys[name], newest_only=True)
        return float(torch.softmax(model.forward_features(f, self._stage_tensor()).float(), -1)[0, 1])

    def head_logits(self, task: str, reencode: bool = False) -> torch.Tensor:
        """Logits ``[1, classes]`` of this stage's gate or corrector on the current window:
        from the cached features, or (``reencode``) encoding every frame of the window again
        (the reference path that benchmarks and tests compare with)."""
        m = self.models
        name = f"{task}_s{self.stage}_T{m.seq_len}"
        model = (m.gates if task == "gate" else m.correctors)[self.stage]
        hist = self.history.action_history()
        if reencode:
            return model(self.history.frames(m.encoder_keys[name]), hist)
        return model.forward_features(self.history.features(m.encoder_keys[name]), hist)

    def _revisit_step(self, p_stop: float) -> str | None:
        """Stage 2 with ``revisit_after_s``: remember the best view; once due, the motion back
        to it, ``"stop"`` when there, ``None`` when not returning (or without a pose)."""
        rv, pose, t = self._revisit, self._obs.get("pose"), self._obs.get("time")
        if rv is None or self.stage != 2 or pose is None:
            return None
        rv.note(p_stop, pose)
        if not rv.due(None if t is None or self._t_start is None else float(t) - self._t_start):
            return None
        return rv.next_motion(pose) or STOP

    def _settle_step(self, p_stop: float) -> str | None:
        """Stage 2 with settle on: the search's next motion, ``"stop"`` when done, else ``None``."""
        st = self._settle  # called when the stop rule fired or a search is under way
        if st is None or self.stage != 2:
            return None
        if not st.active:
            st.begin(p_stop)
        return st.next_motion(p_stop) or STOP

    def _decide(self, t0: float) -> Decision:
        c = self.config
        p_stop = self.stop_prob()
        settling = self._settle is not None and self._settle.active
        self._stop_run = self._stop_run + 1 if p_stop >= self.stop_threshold() else 0
        stop = self._stop_run >= (self.stop_consecutive_s2 if self.stage == 2 else 1)
        p_gate = top = None
        if not (stop or settling) or c.evaluate_all:
            p_gate = float(torch.softmax(self.head_logits("gate").float(), -1)[0, 1])
        corrective = p_gate is not None and p_gate >= c.gate_threshold
        if (corrective and not (stop or settling)) or (c.evaluate_all and p_gate is not None):
            probs = torch.softmax(self.head_logits("corrector").float(), -1)[0]
            top = _top(probs, c.top_k)
        extras = {"stop_prob": round(p_stop, 4), "gate_prob": None if p_gate is None else round(p_gate, 4),
                  "corrector_top": top}
        if stop or settling:
            move = self._settle_step(p_stop)
            if move == STOP:
                return self._decision(STOP, None, f"settle: best neighbouring view (P {self._settle.ref_prob:.2f}, "
                                      f"{len(self._settle.kept)} kept)", t0, settle=True, **extras)
            if move is not None:
                return self._decision(move, 1, f"settle: trying {move} (P {p_stop:.2f})", t0, settle=True, **extras)
            return self._decision(STOP, None, f"stop model ({p_stop:.2f})", t0, **extras)
        back = self._revisit_step(p_stop)
        if back is not None:
            if back == STOP:
                return self._decision(STOP, None, f"revisit: back at the best view (P {self._revisit.best_prob:.2f})",
                                      t0, revisit=True, **extras)
            return self._decision(back, 1, "revisit: back to the best view", t0, revisit=True, **extras)
        if corrective:
            ranked = [ACTIONS[int(j)].name for j in probs.float().argsort(descending=True)]
            held = self._hold_direction(ranked, probs)
            if held != ranked[0]:
                ranked = [held] + [a for a in ranked if a != held]
            if self._escaping(ranked[0]):
                return self._decision(ROUTINE[self.stage], 0, f"loop escape ({ranked[0]}; gate {p_gate:.2f})", t0,
                                      loop_escape=True, **extras)
            action = self._first_allowed(ranked)
            note = f"corrector (gate {p_gate:.2f})"
            if held != action:
                note += f", {held} vetoed by force"
            elif held != ACTIONS[int(probs.argmax())].name:
                note += f", holds {held} (reversal margin)"
            return self._decision(action, int(action != ROUTINE[self.stage]), note, t0, **extras)
        return self._decision(ROUTINE[self.stage], 0, f"routine (gate {p_gate:.2f})", t0, **extras)


class UltraHiTSinglePolicy(UltraHiTPolicy):
    """The hierarchy with single-frame gate and corrector (``T = 1``)."""

    name = "ultrahit-single"
    description = "Hier, single-frame (learned): the UltraHiT hierarchy with T = 1"

    def _seq_len(self) -> int | None:
        if self.config.seq_len not in (None, 1):
            raise ValueError(f"ultrahit-single is the T = 1 variant; seq_len {self.config.seq_len} is the "
                             f"'ultrahit' policy's option")
        return 1


class E2ESinglePolicy(_LearnedBase):
    """The UltraBot-style single-frame baseline: one frame -> 12 motions + stop, per stage."""

    name = "e2e-single"
    description = "E2E single-frame (learned, UltraBot-style): one frame -> 12 motions + stop"
    _kind = "e2e"

    def _decide(self, t0: float) -> Decision:
        m = self.models
        f = self.history.features(m.encoder_keys["e2e"], newest_only=True)
        logits, _ = m.e2e.forward_features(f, torch.tensor([self.stage], device=m.device))
        probs = torch.softmax(logits.float(), -1)[0]
        p_stop = float(probs[E2E_STOP])
        top = _top(probs[:E2E_STOP], self.config.top_k)
        extras = {"stop_prob": round(p_stop, 4), "gate_prob": None, "corrector_top": top}
        if int(probs.argmax()) == E2E_STOP:
            return self._decision(STOP, None, f"e2e stop ({p_stop:.2f})", t0, **extras)
        ranked = [ACTIONS[int(j)].name for j in probs[:E2E_STOP].float().argsort(descending=True)]
        if self._escaping(ranked[0]):
            return self._decision(ROUTINE[self.stage], 0, f"loop escape ({ranked[0]})", t0, loop_escape=True, **extras)
        action = self._first_allowed(ranked)
        return self._decision(action, int(action != ROUTINE[self.stage]), "e2e", t0, **extras)
