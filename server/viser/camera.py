"""Where the 3-D view looks: the probe on the neck, framed from a side the arm does not hide.

A fixed camera cannot frame the probe for every subject and start pose: the arm reaches over
the neck and, seen from a fixed point, often hides the probe behind its links. So the framing
is computed from the state: the camera looks at the probe's face (a little into the image
plane), from the first of a few viewpoints -- fixed in the *patient* frame, so that they keep
their meaning when the patient moves -- whose lines of sight to the probe face, the image plane
and the probe housing miss every Panda link (ray against the links' collision meshes, posed by
the joint angles). It is computed on demand only (a tab connects, *Reset view*, a new episode),
never per tick.

Follow the probe: the update thread shifts a following tab's camera by the probe's motion
(viser moves the look-at point with the position), so the operator's own orbit and zoom stay.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ultrahit.robot.arm import ArmDescription

from ..meshes import link_meshes, link_poses

#: Eye offsets from the look-at point, in the patient frame (x cranial, y the patient's right,
#: z anterior), m: tried in order. First from the feet, to the probe's (right) side and above,
#: about 0.26 m away: the neck reads as a neck (not end-on), the transverse image plane is seen
#: at about 40 degrees from face-on, the probe housing rises from the skin and the arm arcs
#: behind it.
VIEWPOINTS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("feet, right, above", (-0.20, 0.13, 0.10)),
    ("feet, left, above", (-0.22, -0.10, 0.12)),
    ("right side", (-0.06, 0.27, 0.10)),
    ("head, right, above", (0.24, 0.08, 0.12)),
    ("above", (-0.10, 0.02, 0.28)),
)
#: An eye closer than this to the arm's surface is "inside the links".
EYE_CLEARANCE_M = 0.06


@dataclass(frozen=True)
class Framing:
    """A camera placement: ``eye`` looks at ``target`` (world frame, m)."""

    eye: np.ndarray
    target: np.ndarray
    name: str
    clear: bool  #: every line of sight misses the arm, and the eye is outside it


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64) / np.linalg.norm(q))
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def segment_hits(triangles: np.ndarray, start: np.ndarray, end: np.ndarray, eps: float = 1e-9) -> bool:
    """Whether the segment ``start -> end`` crosses any of ``triangles`` ``(M, 3, 3)``
    (Moller-Trumbore, all triangles at once; the end points themselves excluded)."""
    if len(triangles) == 0:
        return False
    d = end - start
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = start - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    qv = np.cross(s, e1)
    v = (qv @ d) * inv
    t = np.einsum("ij,ij->i", qv, e2) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - 1e-6)
    return bool(hit.any())


class ViewFramer:
    """Frames the probe from the robot's joint angles and the probe and patient poses."""

    def __init__(self, arm: ArmDescription, probe_depth_m: float):
        self.arm = arm
        self.depth = float(probe_depth_m)
        # Collision meshes: coarse (a few thousand triangles) and enclosing the visual ones.
        self._parts = {name: [(p.vertices.astype(np.float64), p.faces.astype(np.int64)) for p in parts]
                       for name, parts in link_meshes(arm, visual=False).items()}

    def arm_triangles(self, q: np.ndarray) -> np.ndarray:
        """The Panda links' collision triangles in the world frame, ``(M, 3, 3)``."""
        tris = []
        for name, T in link_poses(self.arm, np.asarray(q, dtype=np.float64)).items():
            for v, f in self._parts.get(name, []):
                w = v @ T[:3, :3].T + T[:3, 3]
                tris.append(w[f])
        return np.concatenate(tris) if tris else np.zeros((0, 3, 3))

    def sight_targets(self, probe7: np.ndarray) -> np.ndarray:
        """What must be in sight: the probe face, the image plane's centre, the housing."""
        p, R = np.asarray(probe7[:3], dtype=np.float64), quat_wxyz_to_matrix(probe7[3:7])
        beam = R[:, 2]
        return np.stack([p, p + beam * self.depth / 2, p - beam * 0.04])

    def visible(self, eye: np.ndarray, probe7: np.ndarray, triangles: np.ndarray) -> bool:
        """Every sight target seen from ``eye`` past the arm, and the eye not inside it."""
        if len(triangles) and np.min(np.linalg.norm(triangles.reshape(-1, 3) - eye, axis=1)) < EYE_CLEARANCE_M:
            return False
        return not any(segment_hits(triangles, eye, t) for t in self.sight_targets(probe7))

    def frame(self, q: np.ndarray, probe7: np.ndarray, patient7: np.ndarray | None) -> Framing:
        """The first clear viewpoint of :data:`VIEWPOINTS` (else the first one)."""
        probe7 = np.asarray(probe7, dtype=np.float64)
        R_wp = quat_wxyz_to_matrix(patient7[3:7]) if patient7 is not None else np.eye(3)
        beam = quat_wxyz_to_matrix(probe7[3:7])[:, 2]
        target = probe7[:3] + beam * self.depth * 0.25  # the face, and the top of the image under it
        tris = self.arm_triangles(q)
        first: Framing | None = None
        for name, offset in VIEWPOINTS:
            eye = target + R_wp @ np.asarray(offset)
            fr = Framing(eye, target, name, self.visible(eye, probe7, tris))
            if fr.clear:
                return fr
            first = first or fr
        assert first is not None
        return first


def place_camera(client: Any, framing: Framing) -> bool:
    """Put a tab's camera at ``framing`` (False: viser knows no camera for it yet)."""
    try:
        client.camera.position = framing.eye
        client.camera.look_at = framing.target  # after the position: keeps the eye where it was put
        client.camera.up_direction = (0.0, 0.0, 1.0)
        return True
    except AssertionError:  # no camera report from the tab yet
        return False


class ProbeFollower:
    """Shifts one tab's camera with the probe (the update thread calls :meth:`update`)."""

    #: Below this probe motion the camera is left alone (every camera message re-renders the tab).
    MIN_STEP_M = 5e-4

    def __init__(self, client: Any):
        self.client = client
        self.enabled = False
        self._anchor: np.ndarray | None = None

    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)
        self._anchor = None  # start from where the probe is now

    def update(self, probe_pos: np.ndarray) -> None:
        if not self.enabled:
            return
        pos = np.asarray(probe_pos, dtype=np.float64)
        if self._anchor is None:
            self._anchor = pos
            return
        delta = pos - self._anchor
        if np.linalg.norm(delta) < self.MIN_STEP_M:
            return
        try:
            self.client.camera.position = np.asarray(self.client.camera.position) + delta  # look-at moves along
        except AssertionError:
            return
        self._anchor = pos
