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
(:class:`~ultrahit.policies.learned.history.FeatureHistory`). How a policy is configured, and the
tuned defaults of its guards, is :mod:`.config`.

The networks run on one of two backends (``LearnedPolicyConfig.backend``, :mod:`.backend`): torch
on the run's checkpoints, or ONNX Runtime on the run's ONNX export without importing torch (a
console's memory). The decision logic here is NumPy and the same for both.

``Decision.extras`` carries what the console shows: ``stage``, ``stop_prob``, ``gate_prob``
("corrective"), ``corrector_top`` (the corrector's ``top_k`` ``[name, probability]``; both
``None`` when not evaluated), ``T`` and ``infer_ms`` (this decision's inference time).
"""
from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from ...core.actions import ACTIONS, OPPOSITE, ROUTINE, STOP, get_action
from ...core.decisions import Decision
from ...models.families import LEARNED_POLICIES
from ..expert_rule import mask_other_stage
from .backend import load_models
from .config import FORCE_STEP_N, LOOP_WINDOW, LearnedPolicyConfig
from .history import FeatureHistory
from .revisit import Revisit
from .run_folder import RunFolderError, RuntimeModels, read_run_json, stage_masked
from .settle import Settle

__all__ = ["E2ESinglePolicy", "LearnedPolicyConfig", "UltraHiTPolicy", "UltraHiTSinglePolicy"]


#: Class index of "stop" in the E2E baseline's output, after the 12 motions (the model's
#: ``E2E_STOP_CLASS``, which this module does not import: that would import torch).
E2E_STOP = len(ACTIONS)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over the last axis, in float32: a probability is then exactly what a float32
    trace stores of it, so a threshold read off a trace fires on the same decision."""
    z = np.asarray(logits, dtype=np.float32)
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def axial_force(obs: dict[str, Any]) -> float | None:
    """The wrist F/T sensor's axial contact force in N (``None`` without a sensor reading): its
    z axis points out of the patient, so pressing is a negative z force."""
    ft = obs.get("force_torque")
    return None if ft is None else -float(np.asarray(ft, dtype=float)[2])


def _ranked(probs: np.ndarray) -> np.ndarray:
    """Class indices, most probable first (ties in index order)."""
    return np.argsort(-probs, kind="stable")


def _top(probs: np.ndarray, k: int) -> list[list[Any]]:
    return [[ACTIONS[int(j)].name, round(float(probs[j]), 4)] for j in _ranked(probs)[:k]]


class _LearnedBase:
    """Loading, stage tracking and the observation check shared by the learned policies."""

    name = ""
    description = ""
    privileged = False
    _kind = ""  # the runtime kind of the models it loads (ultrahit.models.families)

    def __init__(self, config: LearnedPolicyConfig | None = None, **kwargs: Any) -> None:
        cfg = config or LearnedPolicyConfig()
        self.config = replace(cfg, **kwargs) if kwargs else cfg
        c = self.config
        self.models: RuntimeModels = load_models(c.run, self._kind, self._seq_len(), device=c.device,
                                                 precision=c.precision, threads=c.threads, backend=c.backend)
        self._check_inputs()
        # Heads trained on stage-masked state features are fed them masked the same way.
        self._stage_masked = stage_masked(read_run_json(self.models.root))
        self.history = FeatureHistory(self.models.seq_len, self.models.encoder_sizes, self.models.encode)
        k = self.config.stop_consecutive_s2
        self.stop_consecutive_s2: int = k if k is not None else int(self.models.runtime.get("stop_consecutive_s2", 1))
        self.reset()

    def _seq_len(self) -> int | None:
        return self.config.seq_len

    def _check_inputs(self) -> None:
        """Refuse a run whose models see the simulator's state (the ``state`` preset) unless the
        run estimates that state from the image (``perception/``): only the privileged
        ``ultrahit-state`` runs those."""
        if self.models.perception is not None:
            return
        if any(self.models.privileged(k) for k in self.models.encoder_sizes):
            raise RunFolderError(f"run {self.models.root} was trained on the expert's privileged state (preset "
                                 f"state): only the privileged ultrahit-state policy runs it, {self.name} needs a "
                                 f"run trained on images")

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
        self._stage_steps = 0  # decisions in the current stage, the current one included

    def _push(self, obs: dict[str, Any]) -> None:
        img = obs.get("image") if isinstance(obs, dict) else None
        if img is None:
            raise ValueError("a learned policy needs obs['image'] (an environment with render=True)")
        want = self.models.source_size
        shape = tuple(np.shape(img))[:2]
        if want is not None and shape != tuple(want):
            raise RunFolderError(f"the run {self.models.root} was trained on {want[0]}x{want[1]} images, "
                                 f"this observation is {shape[0]}x{shape[1]}")
        self._stage_steps += 1
        perception = self.models.perception
        if perception is None:
            self.history.push(img)
        else:  # heads trained on the expert's state, fed its estimate from this frame
            f = perception.features(img, axial_force(obs), self.stage, self._stage_steps)
            if self._stage_masked:
                f = mask_other_stage(f, self.stage)
            self.history.push_features({k: f for k in self.models.encoder_sizes})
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
        self._stage_steps = 0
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
        self._last = (action, self.stage, self.finished, self.history.snapshot(), self._motions, self._escape,
                      self._stage_steps)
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
        _, self.stage, self.finished, snap, self._motions, self._escape, self._stage_steps = last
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
        return self._decide(t0)

    def _force_guard(self, obs: dict[str, Any]) -> str | None:
        """``down`` / ``up`` when the F/T sensor's axial force is outside ``force_band_n``."""
        band, force = self.config.force_band_n, axial_force(obs)
        self._force = None
        if band is None or force is None:
            return None
        self._force = force
        if force < band[0]:
            return "down"
        if force > band[1]:
            return "up"
        return None

    def _allowed(self, action: str) -> bool:
        """False for a press (ease) that would take the force past the band's top (bottom):
        within one step's force (FORCE_STEP_N) of the edge. Without this veto the guard and
        a model that presses from the image alternate up/down until the timeout."""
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

    def _hold_direction(self, ranked: list[str], probs: np.ndarray) -> str:
        """The reversal hysteresis (``reversal_margin``): ``ranked[0]``, or the previous motion
        when ``ranked[0]`` undoes it without beating it by the margin."""
        margin, prev = self.config.reversal_margin, (self._motions[-1] if self._motions else None)
        top = ranked[0]
        if margin is None or prev is None or OPPOSITE.get(prev) != top:
            return top
        p = {ACTIONS[int(j)].name: float(q) for j, q in enumerate(probs)}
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
    description = LEARNED_POLICIES[name].description
    _kind = LEARNED_POLICIES[name].runtime

    def stop_threshold(self) -> float:
        """The Stop Model's threshold in the current stage."""
        c = self.config
        return c.stop_threshold if self.stage == 1 or c.stop_threshold_s2 is None else c.stop_threshold_s2

    def stop_prob(self) -> float:
        """The Stop Model's probability that the current stage is complete (newest frame); in
        stage 2 the run's own stage-2 Stop Model where it has one (``stop_s2``)."""
        m = self.models
        name = "stop_s2" if self.stage == 2 and m.has("stop_s2") else "stop"
        f = self.history.features(m.encoder_keys[name], newest_only=True)
        return float(softmax(m.stop_logits(name, f, self.stage))[0, 1])

    def head_logits(self, task: str, reencode: bool = False) -> np.ndarray:
        """Logits ``[1, classes]`` of this stage's gate or corrector on the current window:
        from the cached features, or (``reencode``, torch backend only) encoding every frame of
        the window again (the reference path that benchmarks and tests compare with)."""
        m = self.models
        name = f"{task}_s{self.stage}_T{m.seq_len}"
        hist = self.history.action_history()
        if reencode:
            if m.backend != "torch":
                raise RuntimeError(f"re-encoding the window is the torch backend's reference path; this policy "
                                   f"runs on {m.backend}")
            return m.reencoded_head_logits(name, self.history.frames(m.encoder_keys[name]), hist)
        return m.head_logits(name, self.history.features(m.encoder_keys[name]), hist)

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
            p_gate = float(softmax(self.head_logits("gate"))[0, 1])
        corrective = p_gate is not None and p_gate >= c.gate_threshold
        if (corrective and not (stop or settling)) or (c.evaluate_all and p_gate is not None):
            probs = softmax(self.head_logits("corrector"))[0]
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
            ranked = [ACTIONS[int(j)].name for j in _ranked(probs)]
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
            elif held != ACTIONS[int(np.argmax(probs))].name:
                note += f", holds {held} (reversal margin)"
            return self._decision(action, int(action != ROUTINE[self.stage]), note, t0, **extras)
        return self._decision(ROUTINE[self.stage], 0, f"routine (gate {p_gate:.2f})", t0, **extras)


class UltraHiTSinglePolicy(UltraHiTPolicy):
    """The hierarchy with single-frame gate and corrector (``T = 1``)."""

    name = "ultrahit-single"
    description = LEARNED_POLICIES[name].description
    _kind = LEARNED_POLICIES[name].runtime

    def _seq_len(self) -> int | None:
        if self.config.seq_len not in (None, 1):
            raise ValueError(f"ultrahit-single is the T = 1 variant; seq_len {self.config.seq_len} is the "
                             f"'ultrahit' policy's option")
        return 1


class E2ESinglePolicy(_LearnedBase):
    """The UltraBot-style single-frame baseline: one frame -> 12 motions + stop, per stage."""

    name = "e2e-single"
    description = LEARNED_POLICIES[name].description
    _kind = LEARNED_POLICIES[name].runtime

    def _decide(self, t0: float) -> Decision:
        m = self.models
        f = self.history.features(m.encoder_keys["e2e"], newest_only=True)
        probs = softmax(m.e2e_logits(f, self.stage))[0]
        p_stop = float(probs[E2E_STOP])
        top = _top(probs[:E2E_STOP], self.config.top_k)
        extras = {"stop_prob": round(p_stop, 4), "gate_prob": None, "corrector_top": top}
        if int(np.argmax(probs)) == E2E_STOP:
            return self._decision(STOP, None, f"e2e stop ({p_stop:.2f})", t0, **extras)
        ranked = [ACTIONS[int(j)].name for j in _ranked(probs[:E2E_STOP])]
        if self._escaping(ranked[0]):
            return self._decision(ROUTINE[self.stage], 0, f"loop escape ({ranked[0]})", t0, loop_escape=True, **extras)
        action = self._first_allowed(ranked)
        return self._decision(action, int(action != ROUTINE[self.stage]), "e2e", t0, **extras)
