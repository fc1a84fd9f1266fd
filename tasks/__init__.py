"""The CommNav task. `import tasks` registers CommNav-v0 and SocialNav-v0 with gymnasium.

    import gymnasium as gym, tasks
    env = gym.make("CommNav-v0", num_humans=2, obs_mode="depth", comm_mode="structured")

Entry points are strings so that importing `tasks.config` stays cheap (no MuJoCo import).
"""

import os

# Headless by default: without a display dm_control would try GLFW and warn on every import. EGL works
# on Mesa (CPU) and NVIDIA; set MUJOCO_GL=osmesa (or glfw) before importing to choose otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's CPU rasteriser (llvmpipe, depth_backend="gl" without a GPU) splits every frame over a thread per
# core; for sensor-sized images the hand-offs cost more than the drawing (~1.0 vs ~0.6 ms at 32x24) and
# compete with other envs' processes. It reads LP_NUM_THREADS when EGL starts (dm_control's import).
os.environ.setdefault("LP_NUM_THREADS", "0")

from gymnasium.envs.registration import WrapperSpec  # noqa: E402

from commnav.tasks.config import TaskConfig  # noqa: E402
from commnav.tasks.registration import REGISTERED_ENVS, register_env, register_vector_env  # noqa: E402

# No registered TimeLimit: the task truncates at its own horizon (TaskConfig.max_episode_steps), and
# `gym.make(..., max_episode_steps=N)` sets that horizon (tasks.env.TaskHorizon), so it is one number.
_HORIZON = (WrapperSpec("TaskHorizon", "commnav.tasks.env:TaskHorizon", {}),)
register_env("CommNav-v0", additional_wrappers=_HORIZON)("commnav.tasks.env:CommNavEnv")
register_env("SocialNav-v0", additional_wrappers=_HORIZON)("commnav.tasks.env:SocialNavEnv")
# Their vector forms (tasks.vector): `gym.make_vec("CommNavVec-v0", num_envs=N, mode="processes", ...)`.
register_vector_env("CommNavVec-v0", "CommNav-v0")
register_vector_env("SocialNavVec-v0", "SocialNav-v0")

__all__ = ["REGISTERED_ENVS", "TaskConfig", "register_env", "register_vector_env"]
