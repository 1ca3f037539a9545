"""hgar_env: Gymnasium tasks for H-GAR. Importing it registers the envs; no simulator is loaded."""

from gymnasium.envs.registration import register, registry

# Short task names used on the command line -> registered ids.
TASKS = {
    "pusht": "HGAR-PushT-v0",
    "pusht-m": "HGAR-PushT-M-v0",
}

_ENTRY_POINTS = {
    "HGAR-PushT-v0": "hgar_env.pusht:PushTEnv",
    "HGAR-PushT-M-v0": "hgar_env.pusht_m:PushTMEnv",
}

# Scripted expert of each env: "module:Class", imported on use.
_EXPERTS = {
    "HGAR-PushT-v0": "hgar_env.pusht_expert:PushTExpert",
    "HGAR-PushT-M-v0": "hgar_env.pusht_expert:PushTExpert",
}

for _env_id, _entry in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry, max_episode_steps=300)


def env_id(task: str) -> str:
    """A task name ("pusht") or a registered id ("HGAR-PushT-v0") -> the registered id."""
    if task in _ENTRY_POINTS:
        return task
    if task in TASKS:
        return TASKS[task]
    valid = ", ".join([*TASKS, *_ENTRY_POINTS])
    raise ValueError(f"unknown task {task!r}; valid: {valid}")


def make_expert(task: str, **kwargs):
    """The scripted expert of a task: ``reset()`` per episode, then ``act(info) -> action``."""
    import importlib

    module, cls = _EXPERTS[env_id(task)].split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
