"""MuJoCo scene built in code: Panda + F/T sensor + ultrasound probe, bed and patient neck.

The arm's bodies, joints and inertias come from :func:`ultrahit.robot.arm.arm_description`
(the example-robot-data Panda URDF without its gripper), so the controller's Pinocchio model and
this MuJoCo model describe the same mechanism. Robot link meshes are visual only; the probe is
the only thing that collides, and only with the patient and the bed (contacts between arm links
and the patient are not simulated).

Probe-skin contact is soft. MuJoCo's direct ``solref = (-k, -b)`` is an *acceleration* gain, so
the compiled model's contact regulariser makes the force-indentation slope
``k / (invweight0 * (1 - d))`` with ``d`` the constant impedance from ``solimp``; the builder
inverts that (:func:`contact_solref`) so :class:`ContactConfig` is stated in N/m. The probe face
is a row of small spheres along the array, so the neck's response stiffens as the contact
patch grows, as a real neck under a flat probe does. The neck is a chain of overlapping
capsules; each face sphere touches it through one explicit contact pair, re-pointed every 10 ms
at the capsule it penetrates most (:class:`SkinPairs`), so the skin is felt once and
presses alike all along the neck.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numba import njit

from ultrahit.robot.arm import PANDA_TORQUE_LIMITS, ArmDescription, ToolConfig, arm_description, rpy_to_matrix

Capsule = tuple[Sequence[float], Sequence[float], float]

#: Collision bits (contype, conaffinity). The probe housing (1) touches patient and bed (2);
#: the face spheres (4) touch only the bed (8) by these bits -- their contacts with the neck
#: come from explicit pairs, one per sphere (see :class:`SkinPairs`).
_PROBE_BITS = (1, 2)
_ENV_BITS = (2, 1)
_FACE_BITS = (4, 8)
_BED_BITS = (2 | 8, 1 | 4)


def default_T_world_patient() -> np.ndarray:
    """Default pose of the patient frame in the world (4x4).

    Supine patient, ``P.z`` = world up. The robot stands at the patient's *left* and reaches
    across the neck: the patient's right side (``P.y``) points away from the robot base (world
    ``+x``) and the neck axis (``P.x``, cranial) runs along world ``-y``. The neck axis is 0.42 m
    out and 0.12 m up from the base, so the right anterolateral skin (P ~ (0.02..0.10, 0.04,
    0.04)) lies ~0.46 m out and ~0.16 m up, and the probe points down and medially, back toward
    the base. An IK sweep (cranio-caudal -1..11 cm, skin tilt 25..65 deg, yaw -30..+120 deg)
    keeps every joint >= ~18% of its range from its limits there, with the default tool mount
    (:class:`~ultrahit.robot.arm.ToolConfig`); a robot on the patient's right has to bend its wrist
    to the limit to point the beam away from itself.
    """
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t[:3, 3] = [0.42, 0.08, 0.12]
    return t


@dataclass(frozen=True)
class ContactConfig:
    """Probe-skin contact (SI units).

    Stiffness and damping are for the whole face pressed flat; each of the face's contact
    points gets its share (also used for the housing and the bed). Pressing a transverse probe
    on a 60 mm-radius neck, the default gives (measured, closed loop) 1.0 N at 1.0 mm, 2.2 N at
    1.8 mm, 3.5 N at 2.5 mm, 4.9 N at 3.2 mm and 7.5 N at 4.5 mm of indentation -- ~2 N/mm once
    the face has conformed -- with ultrasound-gel friction.
    """

    face_stiffness_n_per_m: float = 2000.0  #: force-indentation slope of the full face
    face_damping_n_s_per_m: float = 50.0  #: tissue viscosity of the full face
    #: MuJoCo solimp d, held constant. Small d makes the regulariser R >> the contact's inverse
    #: inertia, so the contact acts as a spring-damper at all times; a large d (MuJoCo's default
    #: 0.9..0.95) would make it a hard acceleration constraint that only shows this stiffness
    #: at rest, and the probe would sink in slowly with no force.
    impedance: float = 0.01
    friction: float = 0.1  #: sliding friction with gel

    def __post_init__(self) -> None:
        for name in ("face_stiffness_n_per_m", "face_damping_n_s_per_m", "friction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ContactConfig.{name} must be positive and finite, got {v!r}")
        if not 0.0 < self.impedance < 1.0:
            raise ValueError(f"ContactConfig.impedance must be in (0, 1), got {self.impedance!r}")


@dataclass(frozen=True)
class SceneConfig:
    """Everything the scene builder needs besides the neck (SI units)."""

    timestep_s: float = 0.001  #: physics step = control period (1 kHz, like libfranka)
    tool: ToolConfig = field(default_factory=ToolConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    #: reflected rotor inertia per joint, kg m^2 (MuJoCo Menagerie's Panda uses 0.1)
    joint_armature: float = 0.1
    #: viscous joint friction, N m s/rad (identified Panda values are O(0.1..1))
    joint_damping: float = 0.5
    face_spheres: int = 9  #: spheres along the array that form the transducer face
    bed_size_m: tuple[float, float, float] = (2.0, 0.60, 0.05)  #: bed box extents along P x, y, z
    bed_gap_m: float = 0.10  #: bed top lies this far below the patient origin (moves with it)
    include_meshes: bool = True  #: load the Panda STL meshes as visual geoms

    def __post_init__(self) -> None:
        if not (0 < self.timestep_s <= 0.01):
            raise ValueError(f"SceneConfig.timestep_s must be in (0, 0.01] s, got {self.timestep_s!r}")
        if self.joint_armature < 0 or self.joint_damping < 0:
            raise ValueError("SceneConfig.joint_armature and joint_damping must be >= 0")
        if self.face_spheres < 2:
            raise ValueError(f"SceneConfig.face_spheres must be >= 2, got {self.face_spheres!r}")


@dataclass
class Scene:
    """A compiled scene plus the indices the simulator needs."""

    model: mujoco.MjModel
    spec: mujoco.MjSpec
    arm: ArmDescription
    config: SceneConfig
    qpos_adr: np.ndarray  #: qpos index of each of the 7 arm joints
    dof_adr: np.ndarray  #: qvel index of each arm joint
    probe_tip_site: int
    ft_site: int
    force_adr: int  #: sensordata index of the 3 force components
    torque_adr: int  #: sensordata index of the 3 torque components
    probe_body: int
    face_geoms: frozenset[int]
    patient_geoms: frozenset[int]
    patient_mocap: int  #: index into data.mocap_pos / mocap_quat
    face_pairs: np.ndarray  #: explicit contact pair id of each face sphere
    face_pair_geoms: np.ndarray  #: the face sphere geom of each of those pairs
    neck_geoms: np.ndarray  #: geom id of each neck capsule (or sphere)
    neck_segments: np.ndarray  #: (n, 6) capsule axis end points p0, p1 in the patient frame
    neck_radii: np.ndarray  #: (n,) capsule radii
    tool_mass_kg: float  #: mass below the F/T sensor's measuring face
    tool_com_m: np.ndarray  #: its centre of mass in the ft_site frame


def validate_pose(T: np.ndarray, what: str = "pose") -> np.ndarray:
    """Return ``T`` as a float (4, 4) array after checking it is a finite rigid transform."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what} contains non-finite values (NaN/inf); a finite 4x4 transform is required")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: the 3x3 block must be a rotation matrix (orthonormal, det +1)")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: last row must be [0, 0, 0, 1]")
    return T


def _validate_capsules(capsules: Sequence[Capsule]) -> list[tuple[np.ndarray, np.ndarray, float]]:
    out = []
    if len(capsules) == 0:
        raise ValueError("neck_capsules must contain at least one (p0, p1, radius) capsule")
    for i, cap in enumerate(capsules):
        try:
            p0, p1, r = cap
        except (TypeError, ValueError):
            raise ValueError(f"neck_capsules[{i}] must be (p0, p1, radius), got {cap!r}") from None
        a, b = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
        if a.shape != (3,) or b.shape != (3,):
            raise ValueError(f"neck_capsules[{i}]: p0 and p1 must be 3-vectors in the patient frame")
        r = float(r)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and math.isfinite(r) and r > 0):
            raise ValueError(f"neck_capsules[{i}]: points must be finite and radius positive, got r={r!r}")
        out.append((a, b, r))
    return out


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


def _add_arm(spec: mujoco.MjSpec, arm: ArmDescription, cfg: SceneConfig) -> dict[str, mujoco.MjsBody]:
    bodies: dict[str, mujoco.MjsBody] = {}
    base = spec.worldbody.add_body(name="panda_link0")
    bodies["panda_link0"] = base
    for j in arm.joints:
        parent = bodies[j.parent]
        body = parent.add_body(name=j.child, pos=j.xyz, quat=_quat(rpy_to_matrix(j.rpy)))
        bodies[j.child] = body
        if j.kind == "revolute":
            body.add_joint(name=j.name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=j.axis,
                           range=[j.lower, j.upper], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                           armature=cfg.joint_armature, damping=cfg.joint_damping)
    for name, link in arm.links.items():
        body = bodies[name]
        if link.mass > 0:
            body.explicitinertial = True
            body.mass = link.mass
            body.ipos = link.com
            i = link.inertia
            body.fullinertia = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
        if cfg.include_meshes and link.mesh:
            mesh_name = f"mesh_{name}"
            spec.add_mesh(name=mesh_name, file=str(arm.mesh_dir / link.mesh))
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, contype=0, conaffinity=0,
                          group=2, rgba=[0.92, 0.92, 0.95, 1.0], density=0.0)
    return bodies


def _add_tool(spec: mujoco.MjSpec, bodies: dict[str, mujoco.MjsBody], cfg: SceneConfig) -> None:
    t = cfg.tool
    c = cfg.contact
    sensor, probe, tip = bodies["ft_sensor"], bodies["probe"], bodies["probe_tip"]
    sensor.add_geom(name="ft_sensor_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    size=[t.sensor_radius_m, t.sensor_height_m / 2, 0], pos=[0, 0, t.sensor_height_m / 2],
                    contype=0, conaffinity=0, group=1, rgba=[0.6, 0.6, 0.65, 1])
    # The wrench is measured at the sensor's tool-side face, i.e. the probe body's origin.
    probe.add_site(name="ft_site", size=[0.004, 0, 0])
    tip.add_site(name="probe_tip", size=[0.003, 0, 0], rgba=[1, 0, 0, 1])
    hl = t.holder_length_m
    probe.add_geom(name="probe_holder", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.8 * t.sensor_radius_m, hl / 2, 0],
                   pos=[0, 0, hl / 2], contype=0, conaffinity=0, group=1, rgba=[0.2, 0.2, 0.22, 1])
    hx, hy, hz = (s / 2 for s in t.handle_size_m)
    fr = [c.friction, 0.005, 0.0001]
    probe.add_geom(name="probe_handle", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz], pos=[0, 0, hl + hz],
                   contype=_PROBE_BITS[0], conaffinity=_PROBE_BITS[1], friction=fr, group=1,
                   rgba=[0.85, 0.85, 0.8, 1])
    r = t.face_width_m / 2
    x, y, z = (s / 2 for s in t.head_size_m)
    z_top = hl + t.handle_size_m[2]
    # The head's collision box stops 1.2 face radii above the face: shallow contact belongs to
    # the face spheres alone, deep pressing also loads the housing, as on a real probe.
    z_box_bottom = t.tip_offset_m - 1.2 * r
    probe.add_geom(name="probe_head", type=mujoco.mjtGeom.mjGEOM_BOX,
                   size=[x, y, (z_box_bottom - z_top) / 2], pos=[0, 0, (z_top + z_box_bottom) / 2],
                   contype=_PROBE_BITS[0], conaffinity=_PROBE_BITS[1], friction=fr, group=1,
                   rgba=[0.85, 0.85, 0.8, 1])
    probe.add_geom(name="probe_head_vis", type=mujoco.mjtGeom.mjGEOM_BOX, size=[x, y, r * 1.2 / 2],
                   pos=[0, 0, t.tip_offset_m - 0.6 * r], contype=0, conaffinity=0, group=1,
                   rgba=[0.85, 0.85, 0.8, 1])
    half = t.face_length_m / 2 - r
    for k, yk in enumerate(np.linspace(-half, half, cfg.face_spheres)):
        probe.add_geom(name=f"probe_face_{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0],
                       pos=[0, yk, t.tip_offset_m - r], contype=_FACE_BITS[0], conaffinity=_FACE_BITS[1],
                       condim=3, friction=fr, group=1, rgba=[0.3, 0.4, 0.9, 1])


def bed_centre(cfg: "SceneConfig") -> np.ndarray:
    """Centre of the bed box in the patient frame (m): its top ``bed_gap_m`` below P, its head
    end 0.35 m cranial of P."""
    bx, _, bz = cfg.bed_size_m
    return np.array([0.35 - bx / 2, 0.0, -cfg.bed_gap_m - bz / 2])


def _add_patient(spec: mujoco.MjSpec, capsules: list[tuple[np.ndarray, np.ndarray, float]],
                 T_world_patient: np.ndarray, cfg: SceneConfig) -> None:
    c = cfg.contact
    patient = spec.worldbody.add_body(name="patient", mocap=True, pos=T_world_patient[:3, 3],
                                      quat=_quat(T_world_patient[:3, :3]))
    for k, (a, b, r) in enumerate(capsules):
        kw = dict(contype=_ENV_BITS[0], conaffinity=_ENV_BITS[1], condim=3, friction=[c.friction, 0.005, 0.0001],
                  rgba=[0.93, 0.76, 0.65, 1.0], group=1)
        if np.linalg.norm(b - a) < 1e-9:
            patient.add_geom(name=f"neck_{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], pos=a, **kw)
        else:
            patient.add_geom(name=f"neck_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, 0, 0],
                             fromto=np.concatenate([a, b]), **kw)
    # The bed moves with the patient (a geom of the mocap body): patient motion shifts and turns
    # the neck by millimetres and degrees, and a bed fixed in the world would let the neck sink
    # into it or lift off it by as much (the console draws it under the patient frame too).
    bx, by, bz = cfg.bed_size_m
    # The body lies caudal to the neck: the bed runs from 0.35 m cranial of P to the feet.
    patient.add_geom(name="bed", type=mujoco.mjtGeom.mjGEOM_BOX, size=[bx / 2, by / 2, bz / 2],
                     pos=bed_centre(cfg), contype=_BED_BITS[0], conaffinity=_BED_BITS[1],
                     friction=[0.5, 0.005, 0.0001], rgba=[0.55, 0.65, 0.75, 1], group=1)


class SkinPairs:
    """Keeps each face sphere's contact pair pointed at the neck capsule it penetrates most.

    The skin is a union of overlapping capsules. MuJoCo's automatic collisions would report a
    sphere near a joint once per capsule it is in -- on the 8-capsule necks nearly always
    twice -- and press it up to 1.8x as hard as :class:`ContactConfig` says. The union's
    surface at a point is that of the capsule reaching farthest out, so one contact with that
    capsule is the union's own contact. ``update`` (compiled, ~4 us) uses the geom positions of
    the last ``mj_forward`` / ``mj_step``; :class:`~ultrahit.robot.sim.SimRobot` calls it every
    10 ms. A single-capsule neck never needs it (``needed`` is False).
    """

    def __init__(self, scene: Scene, data: mujoco.MjData, T_world_patient: np.ndarray) -> None:
        self.needed = len(scene.neck_radii) > 1
        # Views into MjModel/MjData and arrays made once: update() runs in the 1 kHz loop.
        self._args = [data.geom_xpos, scene.face_pair_geoms, np.eye(4), scene.neck_segments, scene.neck_radii,
                      scene.neck_geoms, scene.face_pairs, scene.model.pair_geom2,
                      np.zeros(len(scene.face_pairs), dtype=np.int64)]
        self.set_patient_pose(T_world_patient)

    def set_patient_pose(self, T_world_patient: np.ndarray) -> None:
        """Where the patient (and so the neck capsules) is now (4x4 world)."""
        self._args[2] = np.ascontiguousarray(T_world_patient, dtype=float)

    def update(self) -> None:
        """Re-point every face sphere's pair at its deepest capsule."""
        _deepest_capsules(*self._args)

    @property
    def capsule_of_sphere(self) -> np.ndarray:
        """Index of the neck capsule each face sphere touches (after the last ``update``)."""
        return self._args[-1].copy()


@njit(cache=True, nogil=True)
def _deepest_capsules(geom_xpos: np.ndarray, spheres: np.ndarray, T: np.ndarray, seg: np.ndarray,
                      radii: np.ndarray, neck_geoms: np.ndarray, pairs: np.ndarray, pair_geom2: np.ndarray,
                      best: np.ndarray) -> None:
    n = radii.shape[0]
    for k in range(spheres.shape[0]):
        g = spheres[k]
        wx, wy, wz = geom_xpos[g, 0] - T[0, 3], geom_xpos[g, 1] - T[1, 3], geom_xpos[g, 2] - T[2, 3]
        px = T[0, 0] * wx + T[1, 0] * wy + T[2, 0] * wz  # R^T (x - t): the patient frame
        py = T[0, 1] * wx + T[1, 1] * wy + T[2, 1] * wz
        pz = T[0, 2] * wx + T[1, 2] * wy + T[2, 2] * wz
        top, arg = -1e300, 0
        for i in range(n):
            ax, ay, az = seg[i, 0], seg[i, 1], seg[i, 2]
            bx, by, bz = seg[i, 3] - ax, seg[i, 4] - ay, seg[i, 5] - az
            vx, vy, vz = px - ax, py - ay, pz - az
            den = bx * bx + by * by + bz * bz
            u = 0.0
            if den > 1e-18:  # a sphere "capsule" (p0 = p1) is its centre
                u = min(1.0, max(0.0, (vx * bx + vy * by + vz * bz) / den))
            dx, dy, dz = vx - u * bx, vy - u * by, vz - u * bz
            depth = radii[i] - np.sqrt(dx * dx + dy * dy + dz * dz)
            if depth > top:
                top, arg = depth, i
        best[k] = arg
        pair_geom2[pairs[k]] = neck_geoms[arg]


def contact_solref(contact: ContactConfig, invweight: float, n_points: int) -> tuple[float, float]:
    """Direct-form ``solref`` giving each of ``n_points`` contact points its share of the face
    stiffness (N/m) and damping (N s/m), against a body whose translational
    ``body_invweight0`` is ``invweight`` (1/kg).

    MuJoCo's contact force is ``(a_ref - a0) / (A + R)`` with the reference acceleration
    ``a_ref = -(b/d) v + (k/d^2) d depth`` and the regulariser ``R = invweight (1 - d) / d``.
    For ``R >> A`` (small ``d``) this is a spring-damper with slope ``k / (invweight (1 - d))``
    (exact at rest for any ``d``) and viscosity ``b / (invweight (1 - d))``; this inverts both.
    """
    d = contact.impedance
    base = invweight * (1.0 - d) / n_points
    return -contact.face_stiffness_n_per_m * base, -contact.face_damping_n_s_per_m * base


def build_scene(neck_capsules: Sequence[Capsule], T_world_patient: np.ndarray | None = None,
                config: SceneConfig | None = None) -> Scene:
    """Build and compile the scene.

    ``neck_capsules`` is ``[(p0, p1, radius), ...]`` in the patient frame (metres), e.g.
    ``Anatomy.skin_capsules()``. ``T_world_patient`` (4x4) places the mocap body ``patient``;
    ``None`` uses :func:`default_T_world_patient`.
    """
    cfg = config or SceneConfig()
    caps = _validate_capsules(neck_capsules)
    T_wp = validate_pose(default_T_world_patient() if T_world_patient is None else T_world_patient,
                         "T_world_patient")
    arm = arm_description(cfg.tool)
    spec = mujoco.MjSpec()
    spec.modelname = "ultrahit_panda_ultrasound"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.fusestatic = False
    spec.compiler.degree = False  # joint ranges are in radians
    spec.option.timestep = cfg.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    # Every collision pair is probe vs patient/bed (a dozen small geoms a side): the BVH
    # midphase costs more than it prunes there, ~8 of ~40 us per step in contact.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    spec.worldbody.add_light(name="top", pos=[0.5, 0.0, 2.0], dir=[0, 0, -1])
    bodies = _add_arm(spec, arm, cfg)
    _add_tool(spec, bodies, cfg)
    _add_patient(spec, caps, T_wp, cfg)
    for j, lim in zip(arm.actuated, PANDA_TORQUE_LIMITS):
        act = spec.add_actuator(name=f"tau_{j.name}", target=j.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-lim, lim]
    spec.add_sensor(name="ft_force", type=mujoco.mjtSensor.mjSENS_FORCE, objtype=mujoco.mjtObj.mjOBJ_SITE,
                    objname="ft_site")
    spec.add_sensor(name="ft_torque", type=mujoco.mjtSensor.mjSENS_TORQUE, objtype=mujoco.mjtObj.mjOBJ_SITE,
                    objname="ft_site")
    model = spec.compile()

    probe_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "probe")
    colliding = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    probe_geoms = [g for g in colliding if model.geom_bodyid[g] == probe_body]
    env_geoms = [g for g in colliding if model.geom_bodyid[g] != probe_body]
    face_names = [model.geom(g).name for g in probe_geoms if model.geom(g).name.startswith("probe_face_")]
    # The N/m calibration needs the compiled body_invweight0, hence a second compile. Contacts
    # mix both geoms' solref; both sides get the same values so the mix is exact. Writing them
    # into the spec (not only the model) keeps exported XML faithful.
    solref = contact_solref(cfg.contact, float(model.body_invweight0[probe_body, 0]), cfg.face_spheres)
    d = cfg.contact.impedance
    solimp = [d, d, 0.001, 0.5, 2.0]
    for g in probe_geoms + env_geoms:  # every collision geom is named by the builders above
        sg = spec.geom(model.geom(g).name)
        sg.solref = solref
        sg.solimp = solimp
    # One explicit pair per face sphere; SimRobot points it at the neck capsule the sphere
    # penetrates most (SkinPairs), so the skin is the capsules' union, felt once.
    mu = cfg.contact.friction
    for name in face_names:
        spec.add_pair(name=f"{name}_skin", geomname1=name, geomname2="neck_0", condim=3,
                      friction=[mu, mu, 0.005, 0.0001, 0.0001], solref=solref, solimp=solimp)
    model = spec.compile()
    patient_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "patient")
    face = frozenset(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in face_names)
    neck = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"neck_{k}") for k in range(len(caps))]
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j.name) for j in arm.actuated]
    sens_f = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
    sens_t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
    return Scene(
        model=model, spec=spec, arm=arm, config=cfg,
        qpos_adr=np.array([model.jnt_qposadr[j] for j in jids]),
        dof_adr=np.array([model.jnt_dofadr[j] for j in jids]),
        probe_tip_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "probe_tip"),
        ft_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ft_site"),
        force_adr=int(model.sensor_adr[sens_f]), torque_adr=int(model.sensor_adr[sens_t]),
        probe_body=probe_body, face_geoms=face,
        # The bed rides on the patient's mocap body but is not the patient.
        patient_geoms=frozenset(g for g in env_geoms if model.geom_bodyid[g] == patient_body
                                and g != mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "bed")),
        face_pairs=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PAIR, f"{n}_skin") for n in face_names]),
        face_pair_geoms=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in face_names]),
        neck_geoms=np.array(neck),
        neck_segments=np.array([np.concatenate([a, b]) for a, b, _ in caps]),
        neck_radii=np.array([r for _, _, r in caps]),
        patient_mocap=int(model.body_mocapid[patient_body]),
        tool_mass_kg=float(model.body_mass[probe_body]),
        tool_com_m=np.array(model.body_ipos[probe_body]),
    )
