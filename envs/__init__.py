"""The pure-functional racing world: MJX drone, gate courses, rewards, observation, curriculum, env."""

# First: MJX prints two "Failed to import warp" lines when its optional Warp backend is absent;
# importing it through the runtime drops exactly those, so importing icarus_jax prints nothing.
from icarus_jax.runtime import import_mjx_quietly

import_mjx_quietly()

from icarus_jax.envs.course import Course  # noqa: E402 (after the quiet MJX import), build_gates, track_alpha
from icarus_jax.envs.curriculum import CurriculumState, init_curriculum, update_curriculum
from icarus_jax.envs.drone import ActionMode, DroneParams, MAX_GATES
from icarus_jax.envs.env import RacingEnv, make_env
from icarus_jax.envs.observation import OBS_SIZE
from icarus_jax.envs.outcome import EpisodeOutcome
from icarus_jax.envs.rewards import RewardParams
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig, stack_stages
from icarus_jax.envs.wrappers import AutoResetWrapper, FreezeOnDone

__all__ = [
    "ActionMode", "AutoResetWrapper", "Course", "CurriculumState", "DEFAULT_STAGES", "DroneParams",
    "EpisodeOutcome", "FreezeOnDone", "MAX_GATES", "OBS_SIZE", "RacingEnv", "RewardParams",
    "StageConfig", "build_gates", "init_curriculum", "make_env", "stack_stages", "track_alpha",
    "update_curriculum",
]
