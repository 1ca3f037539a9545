"""hgar_env: Gymnasium tasks for H-GAR. Importing it registers the envs; no simulator is loaded."""

import functools

from gymnasium.envs.registration import register, registry
from hgar_env.errors import UserError

# Short task names used on the command line -> registered ids.
TASKS = {
    "pusht": "HGAR-PushT-v0",
    "pusht-m": "HGAR-PushT-M-v0",
    "aloha-placement": "HGAR-AlohaPlacement-v0",
    "aloha-drawer": "HGAR-AlohaDrawer-v0",
    "aloha-mouse": "HGAR-AlohaMouse-v0",
    "aloha-towel": "HGAR-AlohaTowel-v0",
}

_ENTRY_POINTS = {
    "HGAR-PushT-v0": "hgar_env.pusht:PushTEnv",
    "HGAR-PushT-M-v0": "hgar_env.pusht_m:PushTMEnv",
    "HGAR-AlohaPlacement-v0": "hgar_env.aloha.placement:AlohaPlacementEnv",
    "HGAR-AlohaDrawer-v0": "hgar_env.aloha.drawer:AlohaDrawerEnv",
    "HGAR-AlohaMouse-v0": "hgar_env.aloha.mouse:AlohaMouseEnv",
    "HGAR-AlohaTowel-v0": "hgar_env.aloha.towel:AlohaTowelEnv",
}
# Time limits (control steps) set at registration.
_MAX_STEPS = {"HGAR-AlohaPlacement-v0": 600, "HGAR-AlohaDrawer-v0": 700, "HGAR-AlohaMouse-v0": 300,
              "HGAR-AlohaTowel-v0": 400}
ALOHA_IDS = tuple(i for i in _ENTRY_POINTS if i.startswith("HGAR-Aloha"))

# Scripted expert of each env: "module:Class", imported on use.
_EXPERTS = {
    "HGAR-PushT-v0": "hgar_env.pusht_expert:PushTExpert",
    "HGAR-PushT-M-v0": "hgar_env.pusht_expert:PushTExpert",
    "HGAR-AlohaPlacement-v0": "hgar_env.aloha.placement:PlacementExpert",
    "HGAR-AlohaDrawer-v0": "hgar_env.aloha.drawer:DrawerExpert",
    "HGAR-AlohaMouse-v0": "hgar_env.aloha.mouse:MouseExpert",
    "HGAR-AlohaTowel-v0": "hgar_env.aloha.towel:TowelExpert",
}


def _make_vector(env_id: str, **kwargs):
    """``gym.make_vec(env_id, num_envs)``'s default for these ids: ``hgar_env.vector.ProcessVectorEnv``."""
    from hgar_env import vector

    return vector.make(env_id, **kwargs)


for _env_id, _entry in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry, max_episode_steps=_MAX_STEPS.get(_env_id, 300),
                 vector_entry_point=functools.partial(_make_vector, _env_id))


def env_id(task: str) -> str:
    """A task name ("pusht") or a registered id ("HGAR-PushT-v0") -> the registered id."""
    if task in _ENTRY_POINTS:
        return task
    if task in TASKS:
        return TASKS[task]
    valid = ", ".join([*TASKS, *_ENTRY_POINTS])
    raise UserError(f"unknown task {task!r}; valid: {valid}")


def task_name(env_id: str) -> str:
    """A registered id -> its short task name ("HGAR-PushT-v0" -> "pusht"); an id without one, itself."""
    return next((name for name, i in TASKS.items() if i == env_id), env_id)


def task_instruction(task: str) -> str:
    """The task's own instruction, the same in every episode: what a policy is conditioned on in training
    and at test. (PushT-M's ``info["instruction"]`` also names each episode's goal pose; the goal reaches
    a policy through its observation instead, which every caller has.)"""
    import importlib

    module, cls = _ENTRY_POINTS[env_id(task)].split(":")
    return getattr(importlib.import_module(module), cls).instruction


def image_kwargs(env_id: str, size: int) -> dict:
    """The ``gym.make`` keywords that give ``env_id``'s camera images ``size`` x ``size`` pixels."""
    if env_id in ALOHA_IDS:
        return {"image_size": size}
    return {"observation_width": size, "observation_height": size}


def make_expert(task: str, **kwargs):
    """The scripted expert of a task: ``reset()`` per episode, then ``act(info) -> action``."""
    import importlib

    module, cls = _EXPERTS[env_id(task)].split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
