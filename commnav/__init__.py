"""CommNav: communication-enabled social navigation on MuJoCo.

Everything installs under this one name: `commnav.scenes` (houses), `commnav.tasks` (the task and its
gymnasium envs), `commnav.policies` (baselines, learned policies, training), `commnav.eval`
(evaluation, reports). `import commnav` registers the environment ids with gymnasium:

    import gymnasium as gym
    import commnav  # noqa: F401  (registers CommNav-v0, SocialNav-v0 and their vector forms)

    env = gym.make("CommNav-v0", num_humans=2, obs_mode="depth", comm_mode="structured")

This package root also holds the utilities every floor shares (`commnav.fileio`, `commnav.progress`),
so that none of `scenes`, `tasks`, `policies`, `eval` is another's utility basement.
"""

__version__ = "0.1.0"

# Registration is cheap (string entry points: no MuJoCo import) and is what `import commnav` promises.
from commnav import tasks  # noqa: E402,F401
