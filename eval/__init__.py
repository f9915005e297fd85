"""The Track Alpha evaluation harness: 100 seeds in one vmapped call, KPIs, grade, plots and video.

The benchmark's definition is `harness`, flying a policy through it `rollout` (`evaluate`), its
KPIs and grade `kpis` and `grade`, its JSON, trajectories and table `report`.

Names are imported lazily, so `import icarus_jax.eval` pulls in neither JAX nor MuJoCo: the CLI
must choose MuJoCo's headless OpenGL backend before MuJoCo is first imported.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "harness": (
        "COURSES", "GATE_SIZE_M", "HARNESS_VERSION", "HEIGHT_M", "MAX_STEPS", "N_EPISODES_DEFAULT",
        "N_GATES", "RADIUS_M", "RANDOM_COURSE_STAGE", "RANDOM_SEED_BASE", "SEED_BASE",
        "TRACK_ALPHA_STAGE", "make_eval_env",
    ),
    "rollout": ("evaluate",),
    "kpis": ("EvalResult", "summarize"),
    "report": ("kpi_table", "load_trajectories", "results_dict", "results_path_for", "write_results",
               "write_trajectories"),
    "grade": ("GRADE_STRINGS", "grade", "grade_letter", "rank_key"),
    "pilot": ("PilotGains", "gains_for_course", "scripted_policy"),
    "plots": ("plot_gate_reach", "plot_trajectories"),
    "video": ("configure_headless_gl", "write_episode_video"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"icarus_jax.eval.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'icarus_jax.eval' has no attribute {name!r}")
