"""The shared 3-D scene of the viser console: Panda, probe, neck skin, vessels, image plane.

Frames (viser scene tree, world = robot base, z up):

- ``/robot/<link>``: one frame per Panda link (posed from the snapshot's joint angles) with
  the link's visual mesh; ``/robot/probe`` carries the F/T sensor and probe housing.
- ``/probe_tip``: the probe frame (ARCHITECTURE.md); the live B-mode image is drawn in its
  y-z plane, from the face to the display depth -- where the beam actually looks -- with a
  yellow outline that stays readable when the texture is small or dim (software WebGL).
- ``/patient``: the patient frame (moves with patient motion), with the semi-transparent neck
  skin, the vessels (a toggle) and the workspace box the probe commands are clipped to.
"""
from __future__ import annotations

import logging
import weakref
from typing import Any

import numpy as np

from ultrahit.anatomy import Anatomy
from ultrahit.anatomy.geometry import X_RANGE
from ultrahit.robot.arm import ToolConfig, arm_description
from ultrahit.robot.sim import WorkspaceBox

from ..meshes import MeshPart, box_edges, link_meshes, link_poses, tube
from .camera import Framing, ViewFramer

log = logging.getLogger(__name__)

VESSEL_COLORS = {"CCA": (200, 30, 40), "ICA": (235, 90, 40), "ECA": (220, 120, 160), "IJV": (40, 80, 200)}
SKIN_COLOR = (236, 190, 160)
#: The image plane's outline: a colour nothing else in the scene has.
PLANE_COLOR = (255, 210, 0)


def _wxyz(R: np.ndarray) -> np.ndarray:
    import viser.transforms as tf
    return tf.SO3.from_matrix(R).wxyz


def _merge(parts: list[MeshPart]) -> list[MeshPart]:
    """One mesh per colour (fewer scene nodes, same picture)."""
    by: dict[tuple[int, int, int], list[MeshPart]] = {}
    for p in parts:
        by.setdefault(p.color, []).append(p)
    out = []
    for color, ps in by.items():
        offs = np.cumsum([0] + [len(p.vertices) for p in ps[:-1]])
        out.append(MeshPart(np.concatenate([p.vertices for p in ps]),
                            np.concatenate([p.faces + np.uint32(o) for p, o in zip(ps, offs)]), color))
    return out


class SceneView:
    """Builds and updates the shared scene from console snapshots (viser update thread)."""

    def __init__(self, server: Any, probe_footprint_m: float, probe_depth_m: float,
                 workspace: WorkspaceBox | None = None, detail: str = "full"):
        self.server = server
        self.arm = arm_description(ToolConfig())
        self.footprint, self.depth = probe_footprint_m, probe_depth_m
        self.workspace = workspace or WorkspaceBox()
        self.detail = detail
        self._frames: dict[str, Any] = {}
        # Weak: the scene must not keep a subject the console has let go alive, and an id()
        # could be a new subject's once the old one is freed (its neck would then not be drawn).
        self._anatomy: weakref.ref[Anatomy] | None = None
        self._vessel_nodes: list[Any] = []
        self._neck_nodes: list[Any] = []
        self._last_robot: np.ndarray | None = None
        self._last_patient: np.ndarray | None = None
        self.vessels_visible = False
        self._image_node: Any = None
        sc = server.scene
        sc.set_up_direction("+z")
        # Explicit lights: software WebGL (and some GPUs) give the environment map little light.
        sc.add_light_ambient("/light/ambient", intensity=0.9)
        sc.add_light_directional("/light/key", intensity=2.0, position=(0.8, 0.6, 1.5),
                                 wxyz=_wxyz(np.eye(3)))
        sc.add_grid("/grid", width=1.6, height=1.6, cell_size=0.1, position=(0.3, 0.0, 0.0))
        self._build_robot()
        self.probe = sc.add_frame("/probe_tip", show_axes=True, axes_length=0.03, axes_radius=0.0015)
        blank = np.zeros((64, 64, 3), dtype=np.uint8)
        # Image plane: local x = probe y (columns), local y = probe z (rows, depth), centred.
        self._image_node = sc.add_image("/probe_tip/bmode", blank, render_width=self.footprint,
                                        render_height=self.depth, format="jpeg", jpeg_quality=70,
                                        wxyz=_wxyz(np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])),
                                        position=(0.0, 0.0, self.depth / 2), cast_shadow=False)
        hw = self.footprint / 2
        corners = np.array([[0, -hw, 0], [0, hw, 0], [0, hw, self.depth], [0, -hw, self.depth]], dtype=np.float32)
        sc.add_line_segments("/probe_tip/outline", np.stack([corners, np.roll(corners, -1, axis=0)], axis=1),
                             colors=PLANE_COLOR, thickness=4.0, thickness_units="screen")
        #: Where a tab's camera goes (on connect, *Reset view*, a new episode): see .camera.
        self.framer = ViewFramer(self.arm, self.depth)
        self.patient = sc.add_frame("/patient", show_axes=False)
        # The bed under the neck (SceneConfig defaults: 2.0 x 0.6 x 0.05 m, top 0.10 m below P).
        sc.add_box("/patient/bed", dimensions=(2.0, 0.6, 0.05), position=(0.35 - 1.0, 0.0, -0.10 - 0.025),
                   color=(140, 165, 190), cast_shadow=False)

    # --- robot -------------------------------------------------------------------------------
    def _build_robot(self) -> None:
        sc = self.server.scene
        meshes = link_meshes(self.arm, visual=self.detail == "full")
        for name in self.arm.links:
            self._frames[name] = sc.add_frame(f"/robot/{name}", show_axes=False)
            for k, part in enumerate(_merge(meshes.get(name, []))):
                sc.add_mesh_simple(f"/robot/{name}/mesh{k}", part.vertices, part.faces, color=part.color,
                                   cast_shadow=False)
        t = self.arm.tool
        hl, hx, hy, hz = t.holder_length_m, *t.handle_size_m
        sc.add_box("/robot/ft_sensor/body", dimensions=(2 * t.sensor_radius_m, 2 * t.sensor_radius_m,
                                                         t.sensor_height_m),
                   position=(0, 0, t.sensor_height_m / 2), color=(150, 150, 160), cast_shadow=False)
        sc.add_box("/robot/probe/holder", dimensions=(0.03, 0.03, hl), position=(0, 0, hl / 2), color=(50, 50, 55),
                   cast_shadow=False)
        sc.add_box("/robot/probe/handle", dimensions=(hx, hy, hz), position=(0, 0, hl + hz / 2),
                   color=(215, 215, 205), cast_shadow=False)
        x, y, z = t.head_size_m
        sc.add_box("/robot/probe/head", dimensions=(x, y, z), position=(0, 0, hl + hz + z / 2),
                   color=(215, 215, 205), cast_shadow=False)
        sc.add_box("/robot/probe/face", dimensions=(t.face_width_m, t.face_length_m, 0.002),
                   position=(0, 0, t.tip_offset_m - 0.001), color=(70, 100, 230), cast_shadow=False)

    def update_robot(self, q: np.ndarray, probe_pose7: np.ndarray) -> None:
        # Unchanged pose, nothing sent: every scene update makes each browser re-render.
        key = np.concatenate([q, probe_pose7])
        if self._last_robot is not None and np.allclose(key, self._last_robot, atol=1e-6):
            return
        self._last_robot = key
        for name, T in link_poses(self.arm, q).items():
            f = self._frames.get(name)
            if f is not None:
                f.position = T[:3, 3]
                f.wxyz = _wxyz(T[:3, :3])
        self.probe.position = probe_pose7[:3]
        self.probe.wxyz = probe_pose7[3:]

    def framing(self, snap: dict[str, Any]) -> Framing | None:
        """The view of the probe on the neck for this snapshot (None: no robot yet)."""
        rob = snap.get("robot")
        if not rob:
            return None
        patient = rob.get("patient_pose")
        return self.framer.frame(np.array(rob["q"]), np.array(rob["pose"]),
                                 np.array(patient) if patient else None)

    def update_patient(self, pose7: np.ndarray) -> None:
        if self._last_patient is not None and np.allclose(pose7, self._last_patient, atol=1e-7):
            return
        self._last_patient = pose7
        self.patient.position = pose7[:3]
        self.patient.wxyz = pose7[3:]

    def update_image(self, image: np.ndarray) -> None:
        small = image[::2, ::2]  # half resolution is plenty at this size on screen
        self._image_node.image = np.repeat(small[:, :, None], 3, axis=2)

    # --- patient -------------------------------------------------------------------------------
    def set_anatomy(self, anatomy: Anatomy) -> None:
        """(Re)build neck and vessels when the subject changes."""
        if self._anatomy is not None and self._anatomy() is anatomy:
            return
        self._anatomy = weakref.ref(anatomy)
        sc = self.server.scene
        for node in self._neck_nodes:
            node.remove()
        self._neck_nodes = self._add_skin(anatomy, *((16, 4) if self.detail == "full" else (6, 2)))
        for node in self._vessel_nodes:
            node.remove()
        self._vessel_nodes = []
        for name, ves in anatomy.vessels.items():
            try:
                v, f = tube(ves.centerline, ves.radius, segments=14, step=8)
            except ValueError:
                continue
            node = sc.add_mesh_simple(f"/patient/vessels/{name}", v, f, color=VESSEL_COLORS.get(name, (180, 60, 60)),
                                      cast_shadow=False, visible=self.vessels_visible)
            self._vessel_nodes.append(node)
        ws = self.workspace
        if ws.frame == "patient":
            sc.add_line_segments("/patient/workspace", box_edges(np.array(ws.lower), np.array(ws.upper)),
                                 colors=(90, 160, 90), thickness=1.5, thickness_units="screen")

    def _add_skin(self, anatomy: Anatomy, sectors: int = 16, slabs: int = 4) -> list[Any]:
        """The neck skin as translucent patches, each its own scene node.

        Browsers draw translucent objects back to front by node position; one closed tube
        would be drawn either entirely before or after the B-mode plane inside it and, writing
        depth, hide the plane. Patches sort individually, so the plane shows through the skin.
        """
        neck = anatomy.neck
        n_ring, n_x = 4 * sectors, 15 * slabs + 1
        xs = np.linspace(X_RANGE[0], X_RANGE[1], n_x)
        axis = np.stack([xs, np.zeros_like(xs), neck.axis_z(xs)], axis=1)
        V, F = tube(axis, neck.radius, segments=n_ring, step=1)
        ring = np.arange(len(F)) // (2 * n_ring)  # which ring interval each face is in
        seg = (np.arange(len(F)) // 2) % n_ring
        nodes = []
        for a in range(sectors):
            for b in range(slabs):
                sel = (seg // (n_ring // sectors) == a) & (ring * slabs // (n_x - 1) == b)
                if not sel.any():
                    continue
                f = F[sel]
                used = np.unique(f)
                remap = np.full(len(V), -1, dtype=np.int64)
                remap[used] = np.arange(len(used))
                c = V[used].mean(axis=0)
                nodes.append(self.server.scene.add_mesh_simple(
                    f"/patient/neck/p{a}_{b}", V[used] - c, remap[f].astype(np.uint32), color=SKIN_COLOR,
                    opacity=0.35, side="double", position=c, cast_shadow=False, receive_shadow=False))
        return nodes

    def set_vessels_visible(self, visible: bool) -> None:
        self.vessels_visible = bool(visible)
        for node in self._vessel_nodes:
            node.visible = self.vessels_visible
