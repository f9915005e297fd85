"""The pure-functional racing world: MJX drone, gate courses, rewards, observation, curriculum, env."""

from icarus_jax.envs.course import Course, build_gates, track_alpha
from icarus_jax.envs.curriculum import CurriculumState, init_curriculum, update_curriculum
from icarus_jax.envs.drone import ActionMode, DroneParams, MAX_GATES
from icarus_jax.envs.env import RacingEnv, make_env, set_curriculum
from icarus_jax.envs.observation import OBS_SIZE
from icarus_jax.envs.rewards import RewardParams
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig, stack_stages

__all__ = [
    "ActionMode", "Course", "CurriculumState", "DEFAULT_STAGES", "DroneParams", "MAX_GATES",
    "OBS_SIZE", "RacingEnv", "RewardParams", "StageConfig", "build_gates", "init_curriculum",
    "make_env", "set_curriculum", "stack_stages", "track_alpha", "update_curriculum",
]
