"""Simulated robot: Panda + F/T sensor + ultrasound probe in MuJoCo, impedance-controlled.

Public entry points:

* :class:`SimRobot` -- physics + 1 kHz Cartesian impedance control, reset/step/actions.
* :func:`build_scene` -- the MuJoCo model (arm from example-robot-data, probe, bed, neck).
* :class:`CartesianImpedanceController` -- the paper's control law on Pinocchio (the per-tick
  arithmetic compiled with numba in :mod:`ultrahit.robot.control_law`).
* :data:`ACTIONS`, :func:`get_action`, :func:`apply_action` -- the 12 probe-frame actions.
"""

from ultrahit.core.actions import (
    ACTIONS,
    NUM_ACTIONS,
    Action,
    ActionConfig,
    action_by_key,
    apply_action,
    get_action,
)
from ultrahit.robot.arm import PANDA_READY_Q, PANDA_TORQUE_LIMITS, ToolConfig, arm_description
from ultrahit.robot.controller import CartesianImpedanceController, ImpedanceConfig, orientation_error
from ultrahit.robot.kinematics import IKConfig, PandaModel
from ultrahit.robot.scene import ContactConfig, Scene, SceneConfig, build_scene, default_T_world_patient, validate_pose
from ultrahit.robot.sim import ActionLog, CommandReport, SimConfig, SimRobot, WorkspaceBox

__all__ = [
    "ACTIONS", "NUM_ACTIONS", "Action", "ActionConfig", "action_by_key", "apply_action", "get_action",
    "PANDA_READY_Q", "PANDA_TORQUE_LIMITS", "ToolConfig", "arm_description",
    "CartesianImpedanceController", "ImpedanceConfig", "orientation_error",
    "IKConfig", "PandaModel",
    "ContactConfig", "Scene", "SceneConfig", "build_scene", "default_T_world_patient", "validate_pose",
    "ActionLog", "CommandReport", "SimConfig", "SimRobot", "WorkspaceBox",
]
