"""A LeRobot policy in ``hgar eval``: ``hgar eval --task pusht --policy lerobot:<dir>``.

``<dir>`` is a LeRobot ``pretrained_model`` directory (``config.json``, ``model.safetensors`` and the
pre/post-processor files that ``lerobot-train`` writes). It is loaded with LeRobot's own code (its policy
class's ``from_pretrained`` and ``make_pre_post_processors``) and run as LeRobot's own evaluation runs it:
each step the observation goes through the preprocessor, ``select_action`` (which keeps LeRobot's action
queue: the policy predicts a chunk and plays ``n_action_steps`` of it) and the postprocessor. Needs the
``lerobot`` package (``pip install -e ".[lerobot]"``, in a venv of its own: docs/datasets.md, LeRobot).

Our observations map to its input keys as ``hgar export --format lerobot`` writes them:
``observation.image`` (PushT; ALOHA ``observation.images.top`` and ``.left_wrist``), ``observation.state``
(the agent position: PushT's ``agent_pos``, ALOHA's joints) and ``observation.environment_state`` (the
object state: PushT's block pose from ``info``, on PushT-M followed by the goal pose where the policy's
environment state has 6 values, as the export writes it; ALOHA's ``environment_state``). A policy that reads any
other key, or images of another number or size than the task renders, is refused with the keys named.

Each env slot holds its own copy of the policy (its action queue) and its own torch random stream, seeded
by the episode's seed, so an episode depends on its seed alone, as with our own policies.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np

from hgar_env.errors import MissingInputError, UserError
from hgar_policy.evaluation.agents import Agent

PREFIX = "lerobot:"
STATE, ENV_STATE, IMAGE = "observation.state", "observation.environment_state", "observation.image"


def load(path: str, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) of a LeRobot ``pretrained_model`` directory, by LeRobot's code."""
    from pathlib import Path

    try:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    except ImportError as err:
        raise UserError(f"--policy lerobot:DIR needs LeRobot: pip install -e \".[lerobot]\" in a venv of its own "
                        f"(docs/datasets.md, LeRobot) ({err})") from None
    if not (Path(path) / "config.json").exists():
        raise MissingInputError(f"no LeRobot policy at {path} (no config.json): give a pretrained_model directory, "
                                "e.g. outputs/train/<run>/checkpoints/last/pretrained_model")
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=path,
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre, post


def plan(env_id: str, inputs: dict) -> tuple[str, dict, dict]:
    """(obs_type, env kwargs, {input key: where it comes from}) for a policy's input features on ``env_id``;
    a one-line error names the keys that cannot be provided."""
    from hgar_env.data.collect import is_aloha

    aloha = is_aloha(env_id)
    cameras = {key: key.removeprefix("observation.images.") for key in inputs if key.startswith("observation.images.")}
    if IMAGE in inputs:
        cameras[IMAGE] = "top"
    known = {STATE, ENV_STATE, *cameras}
    unknown = [k for k in inputs if k not in known]
    if not aloha and len(cameras) > 1:
        unknown += sorted(cameras)
    if aloha:
        from hgar_env.aloha import scene

        unknown += [k for k, cam in cameras.items() if cam not in scene.CAMERAS]
    shapes = {tuple(inputs[k].shape) for k in cameras}
    if len(shapes) > 1 or any(len(s) != 3 or s[1] != s[2] for s in shapes):
        unknown += [f"{k} {list(inputs[k].shape)}" for k in cameras]
    if unknown:
        raise UserError(f"{env_id} cannot provide the LeRobot policy's inputs {', '.join(unknown)}: it gives "
                        f"{IMAGE if not aloha else 'observation.images.' + '/'.join(scene.CAMERAS)} (square), "
                        f"{STATE} and {ENV_STATE}; the policy reads {', '.join(inputs)}")
    size = next(iter(shapes))[1] if shapes else 96
    if not aloha:  # images and agent_pos from the observation, the block (and goal) pose from info
        with_goal = ENV_STATE in inputs and tuple(inputs[ENV_STATE].shape) == (6,)
        return "pixels_agent_pos", {"observation_width": size, "observation_height": size}, \
            {k: "pixels" for k in cameras} | {STATE: "agent_pos", ENV_STATE: "block_goal_pose" if with_goal else "block_pose"}
    sources = {k: f"pixels_{cam}" for k, cam in cameras.items()} | {STATE: "agent_pos", ENV_STATE: "environment_state"}
    if not cameras:
        return "state", {}, sources
    return "pixels_agent_pos", {"image_size": size, "cameras": tuple(dict.fromkeys(cameras.values())),
                                "environment_state": ENV_STATE in inputs}, sources


class LeRobotAgent(Agent):
    """A LeRobot policy directory driven by ``hgar_policy.evaluation.evaluate`` (see the module docstring)."""

    def __init__(self, path: str, env_id: str, device: str = "cpu"):
        import torch

        self.path, self.device = path, device
        self.base, self.pre, self.post = load(path, device)
        cfg = self.base.config
        self.inputs = dict(cfg.input_features)
        self.obs_type, self.env_kwargs, self.sources = plan(env_id, self.inputs)
        env = gym.make(env_id)
        space = env.action_space
        env.close()
        theirs = tuple(cfg.output_features["action"].shape)
        if theirs != tuple(space.shape):
            raise UserError(f"the LeRobot policy's actions have shape {theirs}; {env_id} takes {tuple(space.shape)}")
        self.action_space = space
        self.idle = ((space.low + space.high) / 2).astype(space.dtype)  # for an env whose seeds are used up
        self.slots: dict[int, list] = {}  # env slot -> [policy copy, torch RNG state]
        self._torch = torch

    def describe(self) -> dict:
        cfg = self.base.config
        return {"kind": f"lerobot:{cfg.type}", "path": self.path, "inputs": list(self.inputs),
                "n_action_steps": getattr(cfg, "n_action_steps", None)}

    def start(self, i, seed):
        policy = self.slots[i][0] if i in self.slots else copy.deepcopy(self.base)
        policy.reset()  # empties its action queue, as LeRobot does at each episode's start
        self.slots[i] = [policy, self._torch.Generator().manual_seed(int(seed)).get_state()]

    def _batch(self, obs, info: dict, i: int) -> dict:
        torch = self._torch
        batch = {}
        for key in self.inputs:
            source = self.sources[key]
            if source == "block_goal_pose":
                value = np.concatenate([info["block_pose"], info["goal_pose"]])
            else:
                value = np.asarray(info[source] if source == "block_pose" else obs[source][i])
            if source.startswith("pixels"):
                batch[key] = torch.from_numpy(value).permute(2, 0, 1)[None].float() / 255
            else:
                batch[key] = torch.as_tensor(value, dtype=torch.float32)[None]
        batch["task"] = [str(info.get("instruction", ""))]
        return batch

    def act(self, obs, infos, active):
        torch, out = self._torch, []
        for i, info in enumerate(infos):
            if not active[i]:
                out.append(self.idle)
                continue
            policy, rng = self.slots[i]
            with torch.random.fork_rng(devices=[]), torch.inference_mode():
                torch.set_rng_state(rng)
                action = self.post(policy.select_action(self.pre(self._batch(obs, info, i))))
                self.slots[i][1] = torch.get_rng_state()
            out.append(action.detach().to("cpu").numpy().reshape(-1).astype(self.action_space.dtype))
        return np.stack(out)
