"""Training batches for H-GAR from a demonstration dataset (``hgar_env.data.dataset``).

Per-step inputs are normalised once, up front; a batch is then a few vectorised gathers of windows:
past observation frames at ``cfg.obs_offsets``, future frames at ``cfg.future_offsets`` (the last is the
goal frame), ``H`` actions from the current step, and the ``bank_history`` chunks of actions executed
before it (for the memory bank).
"""

from __future__ import annotations

import re

import numpy as np
import torch

from hgar_env import pusht_geometry as geom
from hgar_env.aloha.base import yaw_of
from hgar_env.data.dataset import Demos, Windows
from hgar_env.errors import UserError
from hgar_env.pusht_m import keypoints_in_goal_frame, to_goal_frame
from hgar_policy.config import HGARConfig
from hgar_policy.keypoints import center_offset, crop_offsets, crop_windows
from hgar_policy.normalize import Normalizer


# where each camera's frames are in a dataset (hgar_env.data.collect): PushT's one image and ALOHA's top camera
# are "img", another camera c is "img_<c>"
def image_key(camera: str) -> str:
    return "img" if camera in ("pixels", "pixels_top") else "img_" + camera.removeprefix("pixels_")


GOAL_CAMERA = "goal_pixels"  # PushT-M's goal image, read as a camera by a policy trained with it


def camera_images(demos: Demos, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """A camera's images in a dataset and, per step, the index of the step's image among them: a camera's
    own frames (T, H, W, 3) with 0..T-1; PushT-M's goal image, one per episode (E, H, W, 3), with each
    step's episode."""
    if camera == GOAL_CAMERA:
        lengths = np.diff(demos.episode_ends, prepend=0)
        return demos.meta["episode_goal_img"], np.repeat(np.arange(demos.n_episodes), lengths)
    images = demos.data[image_key(camera)]
    return images, np.arange(len(images))


def is_aloha_layout(data: dict) -> bool:
    """ALOHA datasets store the joints as ``agent_pos`` and ``state`` = agent_pos + environment_state."""
    return "agent_pos" in data


def frame_of(cfg: HGARConfig) -> str:
    """The frame a policy observes and acts in: PushT-M's ``frame`` env option ("table" by default)."""
    return cfg.env_kwargs.get("frame", "table")


def actions(data: dict[str, np.ndarray], frame: str = "table") -> np.ndarray:
    """The demonstrations' actions as the env takes them in ``frame``: PushT-M's goal frame maps each
    target with the episode's goal (``hgar_env.pusht_m.to_goal_frame``)."""
    if frame == "table":
        return data["action"]
    return to_goal_frame(data["action"], data["goal_state"]).astype(np.float32)


def lowdim_obs(data: dict[str, np.ndarray], frame: str = "table") -> np.ndarray:
    """The low-dim observation per step, as the env gives it: for the PushT family its ``keypoints``
    obs_type (9 T keypoints, the agent, and for PushT-M the goal T's 9 keypoints: (T, 20) or (T, 38)); for
    ALOHA its ``state`` obs_type, agent_pos and environment_state concatenated (``state_keys``). In
    PushT-M's goal frame, the keypoints as ``frame="goal"`` gives them (``keypoints_in_goal_frame``)."""
    if frame != "table":
        return keypoints_in_goal_frame(lowdim_obs(data), data["goal_state"])
    if is_aloha_layout(data):
        return np.asarray(data["state"], dtype=np.float64)
    parts = [data["keypoint"].reshape(len(data["keypoint"]), -1), data["state"][:, :2]]
    if "goal_state" in data:
        x, y, a = (data["goal_state"][:, i : i + 1] for i in range(3))
        u, v = (np.array(geom.KEYPOINTS)[:, i][None] for i in range(2))  # (1, 9)
        gx, gy = x + np.cos(a) * u - np.sin(a) * v, y + np.sin(a) * u + np.cos(a) * v  # (T, 9)
        parts.append(np.stack([gx, gy], axis=-1).reshape(len(x), -1))
    return np.concatenate(parts, axis=1)


def agent_pos(data: dict[str, np.ndarray]) -> np.ndarray:
    """The agent's own state per step, as the env's ``agent_pos``: PushT's (x, y), ALOHA's 7 joints."""
    return data["agent_pos"] if is_aloha_layout(data) else data["state"][:, :2]


def environment_state_names(attrs: dict) -> list[str]:
    """An ALOHA dataset's environment_state columns by name (``<body>_x`` ... ``<body>_qz``, a joint's
    name), from its recorded ``state_convention``."""
    found = re.search(r"environment_state \((.*)\)", attrs.get("state_convention", ""))
    if found is None:
        raise UserError("the dataset's state_convention names no environment_state columns")
    return [n.strip() for n in found.group(1).split(",")]


def object_state(demos: Demos) -> np.ndarray:
    """The objects' state per step (T, S), what a pixel policy must find in its frames. ALOHA: each
    object's position, its heading about the vertical as cos and sin of its yaw and of twice its yaw (the
    second pair alone is defined for an object that looks the same turned by 180°), and the task's joints
    (the drawer's slide); PushT: the block's x, y and the cos and sin of its angle."""
    data = demos.data
    if not is_aloha_layout(data):
        if data["state"].shape[1] < 5:
            raise UserError("the objects' state needs the block's pose in the dataset's state (agent_x, agent_y, "
                            f"block_x, block_y, block_angle); this one has {data['state'].shape[1]} columns")
        block = np.asarray(data["state"][:, 2:5], dtype=np.float64)
        return np.concatenate([block[:, :2], np.cos(block[:, 2:]), np.sin(block[:, 2:])], axis=1)
    env = np.asarray(data["state"][:, data["agent_pos"].shape[1]:], dtype=np.float64)
    names = environment_state_names(demos.attrs)
    if len(names) != env.shape[1]:
        raise UserError(f"the dataset's state_convention names {len(names)} environment_state columns, its state "
                        f"holds {env.shape[1]}")
    col = {n: i for i, n in enumerate(names)}
    parts = []
    for name in names:
        if name.endswith("_x") and name[:-2] + "_qz" in col:  # a body's pose: x, y, z, qw, qx, qy, qz
            body = name[:-2]
            quats = env[:, [col[body + q] for q in ("_qw", "_qx", "_qy", "_qz")]]
            yaw = np.array([yaw_of(q) for q in quats])
            parts += [env[:, col[body + c]] for c in ("_x", "_y", "_z")]
            parts += [np.cos(yaw), np.sin(yaw), np.cos(2 * yaw), np.sin(2 * yaw)]
        elif not re.search(r"_(x|y|z|qw|qx|qy|qz)$", name):  # a joint
            parts.append(env[:, col[name]])
    return np.stack(parts, axis=1)


def zscore(values: np.ndarray, floor: float = 1e-2) -> np.ndarray:
    """Each column to zero mean and unit spread over the dataset; a column that barely moves (a flat
    object's tilt) is divided by ``floor`` instead, so that its noise stays small."""
    return ((values - values.mean(0)) / np.maximum(values.std(0), floor)).astype(np.float32)


def observation_spec(data: dict[str, np.ndarray], obs_mode: str, goal_image: bool = False) -> dict:
    """The config fields that say what a policy trained on ``data`` observes and outputs (HGARConfig);
    ``goal_image``: pixels also read PushT-M's goal image as a second camera."""
    aloha = is_aloha_layout(data)
    cameras = ("pixels_top", "pixels_left_wrist") if aloha else ("pixels",)
    # pixels: the image size; low-dim: the vector's length (a pixel dataset may lack what it is made of,
    # as an imported LeRobotDataset without the block pose does)
    mode = {"image_size": data["img"].shape[1]} if obs_mode == "pixels" else \
        {"lowdim_dim": lowdim_obs({k: v[:1] for k, v in data.items()}).shape[1]}
    return {**mode, "agent_pos_dim": agent_pos(data).shape[1], "action_dim": data["action"].shape[1],
            "state_keys": ("agent_pos", "environment_state") if aloha else (),
            "cameras": (tuple(c for c in cameras if image_key(c) in data) + ((GOAL_CAMERA,) if goal_image else ())
                        if obs_mode == "pixels" else ("pixels",))}


def required_arrays(obs_mode: str, aloha: bool, goal: bool) -> list[str]:
    """The dataset arrays that training with ``obs_mode`` reads (``Demos.require`` names any missing)."""
    if aloha:
        return ["action", "agent_pos", "state"] + (["img", "img_left_wrist"] if obs_mode == "pixels" else [])
    return ["action", "state", "keypoint" if obs_mode == "lowdim" else "img"] + (["goal_state"] if goal else [])


def fit_normalizer(demos: Demos, cfg: HGARConfig) -> Normalizer:
    arrays = {"action": actions(demos.data, frame_of(cfg)), "agent_pos": agent_pos(demos.data)}
    if cfg.obs_mode == "lowdim":
        arrays["obs"] = lowdim_obs(demos.data, frame_of(cfg))
    return Normalizer.fit(arrays)


class TrainingData:
    def __init__(self, demos: Demos, cfg: HGARConfig, normalizer: Normalizer, episodes: np.ndarray,
                 obs_tokens: np.ndarray | None = None, images: list[tuple[np.ndarray, np.ndarray]] | None = None):
        """``obs_tokens`` (T, N, Dt): per-step observation tokens (VAE latents for pixels); for lowdim
        they are built here from the state. ``images``: for the keypoint encoder, each camera's images and
        each step's image among them (``camera_images``), which batches crop."""
        self.cfg, self.episodes = cfg, episodes
        norm = lambda key, a: normalizer.normalize(key, torch.as_tensor(a, dtype=torch.float32)).numpy()  # noqa: E731
        if obs_tokens is None:
            if cfg.obs_mode != "lowdim":
                raise UserError("pixel training needs the frames' latent tokens")
            obs_tokens = norm("obs", lowdim_obs(demos.data, frame_of(cfg)))[:, None, :]  # (T, 1, lowdim_dim)
        action = norm("action", actions(demos.data, frame_of(cfg)))
        data = {"tokens": obs_tokens.astype(np.float32), "action": action, "past_action": action,
                "agent_pos": norm("agent_pos", agent_pos(demos.data))}
        if cfg.encoder == "keypoints" and images is None:
            raise UserError("training the keypoint encoder needs the cameras' images")
        self.images = images if cfg.encoder == "keypoints" else None
        if self.images is not None:  # the past frames' steps, whose images each batch crops
            data["step"] = np.arange(len(action))
        if cfg.aux_state:  # the auxiliary loss's target: the objects' state at the window's step
            data["object_state"] = zscore(object_state(demos))
        steps = Demos(data=data, episode_ends=demos.episode_ends, meta=demos.meta, attrs=demos.attrs)
        Ta = cfg.n_action_steps
        offsets = {
            "tokens": cfg.obs_offsets + cfg.future_offsets,
            "action": range(0, cfg.horizon),
            "past_action": range(-cfg.bank_history * Ta, 0),
            "agent_pos": cfg.obs_offsets,
            **({"step": cfg.obs_offsets} if self.images is not None else {}),
            **({"object_state": [0]} if cfg.aux_state else {}),
        }
        self.windows = Windows(steps, offsets, episodes)
        # every window is conditioned on the task's instruction, as the closed loop is (HGARPolicy.instruction_inputs):
        # a per-episode one (PushT-M's names the goal) would be an episode's name in training and unknown at test
        self.instruction = cfg.instructions[0] if cfg.instructions else ""

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, index: np.ndarray, device="cpu", rng: np.random.Generator | None = None) -> dict:
        """The windows at ``index``; for the keypoint encoder with their past frames' crops, each window's
        and camera's at a corner drawn from ``rng`` (the same over the window's frames), or the centre
        crop without one (validation)."""
        w = self.windows.get(index)
        To = self.cfg.n_obs_steps
        t = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
        extra = {} if self.images is None else {"obs_images": t(self.crops(w["step"], rng))}
        if "object_state" in w:
            extra["object_state"] = t(w["object_state"][:, 0])  # (B, S)
        return {**extra,
            "obs_tokens": t(w["tokens"][:, :To]),  # (B, To, N, Dt)
            "future_tokens": t(w["tokens"][:, To:]),  # (B, F, N, Dt)
            "agent_pos": t(w["agent_pos"]),  # (B, To, Dp)
            "action": t(w["action"]),  # (B, H, Da)
            "action_is_pad": t(w["action_is_pad"]),  # (B, H)
            "past_action": t(w["past_action"]),  # (B, P * Ta, Da)
            "past_action_is_pad": t(w["past_action_is_pad"]),
            "instruction": [self.instruction] * len(index),
        }

    def crops(self, steps: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """(B, To) past steps -> their images (B, To, cameras, crop, crop, 3) uint8, cropped."""
        crop, out = self.cfg.crop_size, []
        for images, at in self.images:
            frames = images[at[steps]]  # (B, To, H, W, 3)
            size = frames.shape[2]
            corner = crop_offsets(rng, len(steps), size, crop) if rng is not None else \
                np.full((len(steps), 2), center_offset(size, crop))
            out.append(crop_windows(frames, corner, crop))
        return np.stack(out, axis=2)
