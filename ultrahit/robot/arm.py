"""Kinematic/inertial description of the Panda arm with the ultrasound tool at its flange.

One description feeds both dynamics engines so that they cannot disagree: the MuJoCo scene
(:mod:`ultrahit.robot.scene`) builds its bodies from :class:`ArmDescription`, and the
controller's Pinocchio model is loaded from :meth:`ArmDescription.to_urdf` of the same object.

The arm comes from the Franka Panda URDF shipped by the PyPI package ``example-robot-data``
(``panda_description/urdf/panda.urdf``). The gripper (``panda_hand``, fingers, ``hand_tcp``) is
dropped; in its place the flange (``panda_link8``) carries

* ``ft_sensor`` -- a 6-axis force/torque sensor like the ATI Mini40 (Ø40 mm, 12.25 mm high,
  50 g, per ATI's datasheet), and
* ``probe`` -- a linear probe like the GE 9L in a holder (handle + head). Its frame origin is
  the sensor's tool-side face (where the wrench is measured, site ``ft_site``).
* ``probe_tip`` -- massless frame at the centre of the transducer face, with the ARCHITECTURE
  probe convention: ``z`` beam into tissue, ``y`` array, ``x`` elevation.

The tool is turned about the flange ``z`` by ``mount_yaw_rad``. The default, 135 deg (the Franka
hand's -45 deg plus a half turn), puts joint 7 near mid-range for the transverse start pose of
the default scene, leaving room for the +90 deg yaw to the longitudinal view and corrections.
"""

from __future__ import annotations

import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

#: Links of the Franka gripper that the ultrasound tool replaces.
_GRIPPER_LINKS = frozenset({"panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"})
_URDF_REL = Path("share/example-robot-data/robots/panda_description")

#: Panda joint torque limits (Franka datasheet; also the URDF ``effort``), N m.
PANDA_TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
#: Franka's "ready" posture, a well-conditioned seed for IK and the null-space target.
PANDA_READY_Q = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def panda_description_dir() -> Path:
    """Return the ``panda_description`` directory installed by ``example-robot-data``.

    The package installs its data under ``<site-packages>/cmeel.prefix/share``; every entry of
    ``sys.path`` and the interpreter prefix are searched. Raises ``FileNotFoundError`` when the
    package is missing.
    """
    roots = [Path(p) / "cmeel.prefix" for p in sys.path if p] + [Path(sys.prefix)]
    for root in roots:
        cand = root / _URDF_REL
        if (cand / "urdf" / "panda.urdf").is_file():
            return cand
    raise FileNotFoundError(
        "panda_description not found: install the PyPI package 'example-robot-data' "
        "(it provides cmeel.prefix/share/example-robot-data/robots/panda_description)"
    )


@dataclass(frozen=True)
class ToolConfig:
    """Force/torque sensor and ultrasound probe mounted at the flange (SI units).

    Defaults: ATI Mini40-like sensor, GE 9L-like linear probe in a printed holder.
    """

    mount_yaw_rad: float = 3 * math.pi / 4  #: tool rotation about flange z (Franka hand: -45 deg)
    sensor_radius_m: float = 0.020  #: Mini40 is Ø40 mm
    sensor_height_m: float = 0.0125  #: flange to tool-side face of the sensor
    sensor_mass_kg: float = 0.050
    holder_length_m: float = 0.020  #: adapter between sensor and probe handle
    handle_size_m: tuple[float, float, float] = (0.026, 0.036, 0.100)  #: x, y, z extents
    head_size_m: tuple[float, float, float] = (0.016, 0.046, 0.030)  #: x, y, z extents
    face_width_m: float = 0.010  #: transducer face along probe x (elevation)
    face_length_m: float = 0.040  #: transducer face along probe y (array)
    probe_mass_kg: float = 0.30  #: probe + holder + cable strain relief

    def __post_init__(self) -> None:
        vals = {
            "sensor_radius_m": self.sensor_radius_m,
            "sensor_height_m": self.sensor_height_m,
            "sensor_mass_kg": self.sensor_mass_kg,
            "holder_length_m": self.holder_length_m,
            "face_width_m": self.face_width_m,
            "face_length_m": self.face_length_m,
            "probe_mass_kg": self.probe_mass_kg,
        }
        for name, v in list(vals.items()) + [
            (f"handle_size_m[{i}]", v) for i, v in enumerate(self.handle_size_m)
        ] + [(f"head_size_m[{i}]", v) for i, v in enumerate(self.head_size_m)]:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ToolConfig.{name} must be a positive finite number, got {v!r}")
        if self.face_length_m > self.head_size_m[1] + 1e-9 or self.face_width_m > self.head_size_m[0] + 1e-9:
            raise ValueError("ToolConfig: the transducer face must fit inside the probe head (x, y extents)")
        if not math.isfinite(self.mount_yaw_rad):
            raise ValueError("ToolConfig.mount_yaw_rad must be finite")

    @property
    def tip_offset_m(self) -> float:
        """Distance from the sensor's tool-side face (``ft_site``) to the transducer face."""
        return self.holder_length_m + self.handle_size_m[2] + self.head_size_m[2]

    @property
    def probe_com_m(self) -> np.ndarray:
        """Probe centre of mass in the probe frame: on the axis, 45% of the way to the tip."""
        return np.array([0.0, 0.0, 0.45 * self.tip_offset_m])


@dataclass
class Link:
    """One rigid link: inertial data in the link frame (kg, m, kg m^2) and an optional mesh."""

    name: str
    mass: float
    com: np.ndarray
    inertia: np.ndarray  # 3x3 about the COM, link axes
    mesh: str | None = None  # STL file name (collision mesh) for MuJoCo visuals


@dataclass
class Joint:
    """A URDF joint: ``origin`` places the child frame in the parent frame."""

    name: str
    kind: str  # "revolute" or "fixed"
    parent: str
    child: str
    xyz: np.ndarray
    rpy: np.ndarray
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 0.0
    velocity: float = 0.0


@dataclass
class ArmDescription:
    """Links and joints of the arm+tool, in chain order from ``panda_link0``."""

    links: dict[str, Link]
    joints: list[Joint]
    mesh_dir: Path
    tool: ToolConfig

    @property
    def actuated(self) -> list[Joint]:
        """The seven revolute joints in order."""
        return [j for j in self.joints if j.kind == "revolute"]

    def to_urdf(self) -> str:
        """URDF text of this description (no geometry) for ``pinocchio.buildModelFromXML``."""
        root = ET.Element("robot", name="panda_ultrasound")
        for link in self.links.values():
            el = ET.SubElement(root, "link", name=link.name)
            inert = ET.SubElement(el, "inertial")
            ET.SubElement(inert, "origin", xyz=_fmt(link.com), rpy="0 0 0")
            ET.SubElement(inert, "mass", value=repr(float(link.mass)))
            i = link.inertia
            ET.SubElement(inert, "inertia", {
                k: repr(float(i[a, b])) for k, (a, b) in
                {"ixx": (0, 0), "iyy": (1, 1), "izz": (2, 2), "ixy": (0, 1), "ixz": (0, 2), "iyz": (1, 2)}.items()
            })
        for j in self.joints:
            el = ET.SubElement(root, "joint", name=j.name, type=j.kind)
            ET.SubElement(el, "origin", xyz=_fmt(j.xyz), rpy=_fmt(j.rpy))
            ET.SubElement(el, "parent", link=j.parent)
            ET.SubElement(el, "child", link=j.child)
            if j.kind == "revolute":
                ET.SubElement(el, "axis", xyz=_fmt(j.axis))
                ET.SubElement(el, "limit", lower=repr(float(j.lower)), upper=repr(float(j.upper)),
                              effort=repr(float(j.effort)), velocity=repr(float(j.velocity)))
        return ET.tostring(root, encoding="unicode")


def _fmt(v: np.ndarray) -> str:
    return " ".join(repr(float(x)) for x in v)


def _vec(text: str | None, default: str = "0 0 0") -> np.ndarray:
    return np.array([float(x) for x in (text or default).split()])


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix: ``Rz(y) Ry(p) Rx(r)``."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _box_inertia(mass: float, size: tuple[float, float, float]) -> np.ndarray:
    x, y, z = size
    return np.diag([mass * (y * y + z * z), mass * (x * x + z * z), mass * (x * x + y * y)]) / 12.0


def _parse_panda(urdf: Path) -> tuple[dict[str, Link], list[Joint]]:
    root = ET.parse(urdf).getroot()
    links: dict[str, Link] = {}
    for el in root.findall("link"):
        name = el.get("name", "")
        if name in _GRIPPER_LINKS:
            continue
        inert = el.find("inertial")
        mass, com, inertia = 0.0, np.zeros(3), np.zeros((3, 3))
        if inert is not None:
            origin = inert.find("origin")
            if origin is not None and np.any(_vec(origin.get("rpy")) != 0.0):
                raise ValueError(f"{urdf}: rotated inertial frames are not supported (link {name})")
            com = _vec(origin.get("xyz") if origin is not None else None)
            mass = float(inert.find("mass").get("value"))  # type: ignore[union-attr]
            a = {k: float(v) for k, v in inert.find("inertia").attrib.items()}  # type: ignore[union-attr]
            inertia = np.array([[a["ixx"], a["ixy"], a["ixz"]],
                                [a["ixy"], a["iyy"], a["iyz"]],
                                [a["ixz"], a["iyz"], a["izz"]]])
        mesh = None
        mesh_el = el.find("collision/geometry/mesh")
        if mesh_el is not None:
            # "package://.../collision/link3.stl" -> "link3.stl": MuJoCo wants plain file names.
            mesh = mesh_el.get("filename", "").rsplit("/", 1)[-1]
        links[name] = Link(name, mass, com, inertia, mesh)
    joints = []
    for el in root.findall("joint"):
        child = el.find("child").get("link")  # type: ignore[union-attr]
        if child in _GRIPPER_LINKS:
            continue
        origin = el.find("origin")
        j = Joint(
            name=el.get("name", ""), kind=el.get("type", ""),
            parent=el.find("parent").get("link"),  # type: ignore[union-attr]
            child=child,  # type: ignore[arg-type]
            xyz=_vec(origin.get("xyz") if origin is not None else None),
            rpy=_vec(origin.get("rpy") if origin is not None else None),
        )
        if j.kind == "revolute":
            j.axis = _vec(el.find("axis").get("xyz"))  # type: ignore[union-attr]
            lim = el.find("limit").attrib  # type: ignore[union-attr]
            j.lower, j.upper = float(lim["lower"]), float(lim["upper"])
            j.effort, j.velocity = float(lim["effort"]), float(lim["velocity"])
        elif j.kind != "fixed":
            raise ValueError(f"{urdf}: unsupported joint type {j.kind!r} ({j.name})")
        joints.append(j)
    return links, joints


def _order_chain(joints: list[Joint], root: str) -> list[Joint]:
    by_parent = {j.parent: j for j in joints}
    if len(by_parent) != len(joints):
        raise ValueError("arm description must be a serial chain")
    out, cur = [], root
    while cur in by_parent:
        out.append(by_parent[cur])
        cur = by_parent[cur].child
    if len(out) != len(joints):
        raise ValueError("arm description has joints not connected to the chain")
    return out


@lru_cache(maxsize=8)
def arm_description(tool: ToolConfig = ToolConfig()) -> ArmDescription:
    """Parse the Panda URDF, drop the gripper and attach the F/T sensor and probe.

    Cached per ``tool``; treat the result as read-only.
    """
    pdir = panda_description_dir()
    links, joints = _parse_panda(pdir / "urdf" / "panda.urdf")
    t = tool
    r = t.sensor_radius_m
    h = t.sensor_height_m
    m = t.sensor_mass_kg
    sensor_inertia = np.diag([m * (3 * r * r + h * h) / 12, m * (3 * r * r + h * h) / 12, m * r * r / 2])
    links["ft_sensor"] = Link("ft_sensor", m, np.array([0.0, 0.0, h / 2]), sensor_inertia)
    # The probe's inertia is that of a box the size of the handle, a fair lump for a handheld probe.
    probe_box = (t.handle_size_m[0], t.handle_size_m[1], t.tip_offset_m)
    links["probe"] = Link("probe", t.probe_mass_kg, t.probe_com_m, _box_inertia(t.probe_mass_kg, probe_box))
    links["probe_tip"] = Link("probe_tip", 0.0, np.zeros(3), np.zeros((3, 3)))
    joints += [
        Joint("ft_sensor_joint", "fixed", "panda_link8", "ft_sensor", np.zeros(3),
              np.array([0.0, 0.0, t.mount_yaw_rad])),
        Joint("probe_joint", "fixed", "ft_sensor", "probe", np.array([0.0, 0.0, h]), np.zeros(3)),
        Joint("probe_tip_joint", "fixed", "probe", "probe_tip", np.array([0.0, 0.0, t.tip_offset_m]),
              np.zeros(3)),
    ]
    chain = _order_chain(joints, "panda_link0")
    ordered = {"panda_link0": links["panda_link0"]}
    for j in chain:
        ordered[j.child] = links[j.child]
    return ArmDescription(ordered, chain, pdir / "meshes" / "collision", tool)
