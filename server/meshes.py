"""Triangle meshes for the 3-D console: the Panda's links, tubes for vessels and the neck.

The Panda's visual meshes in ``example-robot-data`` are COLLADA files. ``viser.extras.ViserUrdf``
would load them through ``yourdfpy`` + ``pycollada``, which this environment lacks -- and it
would also draw the Franka hand that the ultrasound tool replaces. So this module reads the
same URDF's meshes itself: a small COLLADA reader (positions, triangles, node matrices,
diffuse colours: all these files use) with the collision STLs (trimesh) as fallback, and
:func:`link_poses` gives each link's pose from the joint angles by the URDF's own chain
(:func:`ultrahit.robot.arm.arm_description`, the model MuJoCo and Pinocchio also use).
"""
from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ultrahit.robot.arm import ArmDescription, rpy_to_matrix

log = logging.getLogger(__name__)
_NS = {"c": "http://www.collada.org/2005/11/COLLADASchema"}


@dataclass
class MeshPart:
    """One coloured triangle mesh in its link's frame."""

    vertices: np.ndarray  # (N, 3) float32, m
    faces: np.ndarray  # (M, 3) uint32
    color: tuple[int, int, int]


def _floats(text: str | None) -> np.ndarray:
    return np.array((text or "").split(), dtype=np.float64)


def read_collada(path: Path) -> list[MeshPart]:
    """Triangles of a COLLADA file, one part per node and material, node transforms applied."""
    root = ET.parse(path).getroot()
    colors: dict[str, tuple[int, int, int]] = {}
    for eff in root.iterfind(".//c:library_effects/c:effect", _NS):
        c = eff.find(".//c:diffuse/c:color", _NS)
        rgb = _floats(c.text)[:3] if c is not None else np.array([0.8, 0.8, 0.8])
        colors[eff.get("id", "")] = tuple(int(round(255 * float(np.clip(v, 0, 1)))) for v in rgb)  # type: ignore[misc]
    mat_color: dict[str, tuple[int, int, int]] = {}
    for mat in root.iterfind(".//c:library_materials/c:material", _NS):
        inst = mat.find("c:instance_effect", _NS)
        url = (inst.get("url", "") if inst is not None else "").lstrip("#")
        mat_color[mat.get("id", "")] = colors.get(url, (200, 200, 200))
    geoms: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    for geom in root.iterfind(".//c:library_geometries/c:geometry", _NS):
        mesh = geom.find("c:mesh", _NS)
        if mesh is None:
            continue
        sources = {s.get("id", ""): _floats(s.findtext("c:float_array", default="", namespaces=_NS))
                   for s in mesh.iterfind("c:source", _NS)}
        verts = {}
        for v in mesh.iterfind("c:vertices", _NS):
            pin = v.find("c:input[@semantic='POSITION']", _NS)
            if pin is not None:
                verts[v.get("id", "")] = sources[pin.get("source", "").lstrip("#")].reshape(-1, 3)
        parts = []
        for tri in mesh.iterfind("c:triangles", _NS):
            inputs = tri.findall("c:input", _NS)
            stride = 1 + max(int(i.get("offset", "0")) for i in inputs)
            vin = next(i for i in inputs if i.get("semantic") == "VERTEX")
            pos = verts[vin.get("source", "").lstrip("#")]
            idx = np.array(tri.findtext("c:p", default="", namespaces=_NS).split(), dtype=np.int64)
            faces = idx.reshape(-1, stride)[:, int(vin.get("offset", "0"))].reshape(-1, 3)
            parts.append((tri.get("material", ""), pos, faces))
        geoms[geom.get("id", "")] = parts
    out: list[MeshPart] = []
    for node in root.iterfind(".//c:library_visual_scenes//c:node", _NS):
        m = node.find("c:matrix", _NS)
        T = _floats(m.text).reshape(4, 4) if m is not None else np.eye(4)
        for ig in node.iterfind("c:instance_geometry", _NS):
            binds = {im.get("symbol", ""): im.get("target", "").lstrip("#")
                     for im in ig.iterfind(".//c:instance_material", _NS)}
            for sym, pos, faces in geoms.get(ig.get("url", "").lstrip("#"), []):
                used = np.unique(faces)
                remap = np.full(len(pos), -1, dtype=np.int64)
                remap[used] = np.arange(len(used))
                v = pos[used] @ T[:3, :3].T + T[:3, 3]
                out.append(MeshPart(v.astype(np.float32), remap[faces].astype(np.uint32),
                                    mat_color.get(binds.get(sym, sym), (200, 200, 200))))
    return out


def link_meshes(arm: ArmDescription, visual: bool = True) -> dict[str, list[MeshPart]]:
    """Visual meshes per link (COLLADA), else (or with ``visual=False``) the collision STL."""
    visual_dir = arm.mesh_dir.parent / "visual"
    out: dict[str, list[MeshPart]] = {}
    for name, link in arm.links.items():
        if not link.mesh:
            continue
        dae = visual_dir / (Path(link.mesh).stem + ".dae")
        if visual:
            try:
                out[name] = read_collada(dae)
                continue
            except (OSError, ET.ParseError, KeyError, StopIteration, ValueError) as e:
                log.warning("visual mesh %s unreadable (%s); using the collision mesh", dae, e)
        try:
            import trimesh
            m = trimesh.load(arm.mesh_dir / link.mesh, force="mesh")
            out[name] = [MeshPart(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32),
                                  (235, 235, 240))]
        except Exception as e:  # a missing mesh must not stop the console
            log.warning("collision mesh of %s unreadable: %s", name, e)
    return out


def _axis_angle(axis: np.ndarray, a: float) -> np.ndarray:
    x, y, z = axis / np.linalg.norm(axis)
    c, s, C = math.cos(a), math.sin(a), 1 - math.cos(a)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def link_poses(arm: ArmDescription, q: np.ndarray) -> dict[str, np.ndarray]:
    """World (base) pose of every link for joint angles ``q`` (URDF: origin, then joint)."""
    T = {"panda_link0": np.eye(4)}
    i = 0
    for j in arm.joints:
        A = np.eye(4)
        A[:3, :3] = rpy_to_matrix(j.rpy)
        A[:3, 3] = j.xyz
        Tj = T[j.parent] @ A
        if j.kind == "revolute":
            R = np.eye(4)
            R[:3, :3] = _axis_angle(j.axis, float(q[i]))
            Tj = Tj @ R
            i += 1
        T[j.child] = Tj
    return T


def tube(centerline: np.ndarray, radius: np.ndarray | float, segments: int = 16,
         step: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A closed-ring tube along a polyline (every ``step``-th point); (vertices, faces)."""
    pts = np.asarray(centerline, dtype=np.float64)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(pts),))
    keep = np.unique(np.r_[np.arange(0, len(pts), step), len(pts) - 1])
    pts, r = pts[keep], r[keep]
    if len(pts) < 2:
        raise ValueError("a tube needs at least two centreline points")
    t = np.gradient(pts, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    # Parallel transport of a normal keeps the rings from twisting along the tube.
    n = np.cross(t[0], [0.0, 0.0, 1.0] if abs(t[0][2]) < 0.9 else [1.0, 0.0, 0.0])
    n /= np.linalg.norm(n)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    verts = []
    for k in range(len(pts)):
        if k:
            n = n - np.dot(n, t[k]) * t[k]
            n /= np.linalg.norm(n)
        b = np.cross(t[k], n)
        ring = pts[k] + r[k] * (np.cos(ang)[:, None] * n + np.sin(ang)[:, None] * b)
        verts.append(ring)
    V = np.concatenate(verts)
    faces = []
    for k in range(len(pts) - 1):
        a0, a1 = k * segments, (k + 1) * segments
        for s in range(segments):
            s1 = (s + 1) % segments
            faces += [(a0 + s, a1 + s1, a1 + s), (a0 + s, a0 + s1, a1 + s1)]  # outward
    return V.astype(np.float32), np.array(faces, dtype=np.uint32)


def box_edges(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The 12 edges of an axis-aligned box as (12, 2, 3) segments."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.array([[c[a], c[b]] for a, b in edges], dtype=np.float32)
