"""The 3-D view's framing of the probe (no browser: the geometry; the browser test checks the tab)."""
from __future__ import annotations

import numpy as np

from server.viser.camera import VIEWPOINTS, ProbeFollower, ViewFramer, quat_wxyz_to_matrix, segment_hits
from ultrahit.robot.arm import ToolConfig, arm_description

# The standard subject's good start as the console places it (snapshot values).
Q = np.array([-0.101, 0.597, 0.222, -1.593, -0.049, 1.337, -0.687])
PROBE = np.array([0.462, 0.047, 0.154, 0.292, 0.661, -0.629, -0.285])
PATIENT = np.array([0.42, 0.08, 0.12, 0.70711, 0.0, 0.0, -0.70711])


def test_segment_hits_a_triangle_only_between_the_end_points():
    tri = np.array([[[0.0, -1, -1], [0.0, 1, -1], [0.0, 0, 1]]])
    assert segment_hits(tri, np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]))
    assert not segment_hits(tri, np.array([-1.0, 0, 0]), np.array([-0.5, 0, 0]))  # stops short of it
    assert not segment_hits(tri, np.array([-1.0, 5, 0]), np.array([1.0, 5, 0]))  # passes beside it
    assert not segment_hits(np.zeros((0, 3, 3)), np.zeros(3), np.ones(3))


def test_the_view_looks_at_the_probe_face_past_the_arm():
    framer = ViewFramer(arm_description(ToolConfig()), probe_depth_m=0.04)
    fr = framer.frame(Q, PROBE, PATIENT)
    assert fr.clear and fr.name == VIEWPOINTS[0][0]
    beam = quat_wxyz_to_matrix(PROBE[3:])[:, 2]
    assert np.allclose(fr.target, PROBE[:3] + beam * 0.01)
    assert 0.2 < np.linalg.norm(fr.eye - fr.target) < 0.35  # close enough to read the image plane
    # From the feet (patient -x is world +y here), above the neck and the bed.
    assert fr.eye[1] > fr.target[1] + 0.1 and fr.eye[2] > fr.target[2] + 0.05
    tris = framer.arm_triangles(Q)
    assert len(tris) > 1000
    for target in framer.sight_targets(PROBE):
        assert not segment_hits(tris, fr.eye, target)


def test_a_hidden_viewpoint_gives_way_to_the_next():
    framer = ViewFramer(arm_description(ToolConfig()), probe_depth_m=0.04)
    first = framer.frame(Q, PROBE, PATIENT)
    # A wall across the first viewpoint's lines of sight (as a link would be).
    mid = (first.eye + first.target) / 2
    d = (first.eye - first.target) / np.linalg.norm(first.eye - first.target)
    u = np.cross(d, [0.0, 0, 1]) / np.linalg.norm(np.cross(d, [0.0, 0, 1]))
    v = np.cross(d, u)
    wall = np.array([[mid - 0.2 * u - 0.2 * v, mid + 0.2 * u - 0.2 * v, mid + 0.2 * u + 0.2 * v],
                     [mid - 0.2 * u - 0.2 * v, mid + 0.2 * u + 0.2 * v, mid - 0.2 * u + 0.2 * v]])
    framer.arm_triangles = lambda q: np.concatenate([ViewFramer.arm_triangles(framer, q), wall])  # type: ignore
    fr = framer.frame(Q, PROBE, PATIENT)
    assert fr.clear and fr.name != first.name
    assert not any(segment_hits(wall, fr.eye, t) for t in framer.sight_targets(PROBE))


class _Camera:
    def __init__(self) -> None:
        self.position = np.array([1.0, 1.0, 1.0])


class _Client:
    def __init__(self) -> None:
        self.camera = _Camera()


def test_following_shifts_the_camera_by_the_probe_motion():
    client = _Client()
    f = ProbeFollower(client)
    f.update(np.zeros(3))  # off: nothing
    assert np.allclose(client.camera.position, 1.0)
    f.set_enabled(True)
    f.update(np.zeros(3))  # the anchor
    f.update(np.array([1e-4, 0, 0]))  # below the step: left alone
    assert np.allclose(client.camera.position, 1.0)
    f.update(np.array([0.002, 0.0, -0.001]))
    assert np.allclose(client.camera.position, [1.002, 1.0, 0.999])
