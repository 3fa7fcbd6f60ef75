"""The robosuite tasks. They are defined once, in ``d3p_client.sim``, so that training, evaluation and
a simulated robot driven through the server all run the very same environment."""

from d3p_client.sim import OBS_KEYS, TASKS, TaskEnv, TaskSpec, flatten_obs, get_task

__all__ = ["OBS_KEYS", "TASKS", "TaskEnv", "TaskSpec", "flatten_obs", "get_task"]
