"""The scanning environment: ScanEnv, start conditions, patient motion and view scoring."""
from .conditions import START_KINDS, MotionEvent, MotionSchedule, StartConfig, start_pose
from .scan_env import EnvConfig, ScanEnv, pose_error, pose_to_vec
from .scoring import ViewScores, ViewScoring, score_view

__all__ = ["START_KINDS", "MotionEvent", "MotionSchedule", "StartConfig", "start_pose", "EnvConfig",
           "ScanEnv", "pose_error", "pose_to_vec", "ViewScores", "ViewScoring", "score_view"]
