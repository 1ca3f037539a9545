"""What the single-arm ALOHA tasks share: the MuJoCo step, cameras, observations, stages and checks.

A task subclasses ``AlohaTask`` and supplies its scene (``_scene``), where the objects start
(``_place``), the geometric condition of each stage (``_conditions``) and, optionally, dense reward terms
(``_dense_terms``). The class docstrings of the tasks hold their specs; this module holds the common ones:

Action: 7 absolute joint targets (waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate in rad;
gripper = each finger's offset in m), bounded by the actuator ranges (``hgar_env.aloha.scene``). A
target outside them is clipped and ``info["action_clipped"]`` says so; a NaN raises ``ValueError``.

Observation (a flat Dict): ``pixels_<camera>`` (H, W, 3) uint8 for each of ``cameras`` (default
``top`` and ``left_wrist``, 96 x 96); ``agent_pos`` (7,) the joint positions in the action's units;
with ``environment_state=True`` also ``environment_state``: the task's object poses (x, y, z, qw, qx, qy,
qz each) and joint values, in the order of ``state_names``. ``obs_type="state"`` (for low-dim policies
and fast RL) drops the cameras: ``agent_pos`` and ``environment_state`` only, nothing rendered.

Stages are completed in order: a stage counts once its condition holds with all earlier stages done,
and stays done. ``info["stages"]`` holds each flag, ``info["stage"]`` the count, ``info["is_success"]``
the task's success. Reward: ``"sparse"`` (default) pays the stage count at each step; ``"dense"`` adds the
task's shaping terms, each reported in ``info`` as ``reward_<term>`` (at reset too): every task's are a reach term
(0.25 at most) and one of its own (0.5), for the stage under way, so they sum to at most ``DENSE_MAX``
(0.75), reached when the task is done. The episode terminates on success
(``terminate_on_success``). A physics blow-up (a non-finite acceleration, which MuJoCo answers by
resetting the data, or velocities above 1e3) restores the last good state and truncates the episode with
``info["physics_unstable"] = True``.
"""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from hgar_env.aloha import scene
from hgar_env.errors import UserError

ACTION_LOW = np.append(scene.JOINT_RANGES[:, 0], scene.GRIPPER_RANGE[0]).astype(np.float32)
ACTION_HIGH = np.append(scene.JOINT_RANGES[:, 1], scene.GRIPPER_RANGE[1]).astype(np.float32)
REWARDS = ("sparse", "dense")
DENSE_MAX = 0.75  # the dense terms' sum when the task is done (reach 0.25 + the task's own 0.5)
OBS_TYPES = ("pixels_agent_pos", "state")
MAX_QVEL = 1e3


class AlohaTask(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(1 / (scene.TIMESTEP * scene.SUBSTEPS))}
    instruction: str = ""
    stage_names: tuple[str, ...] = ()
    state_bodies: tuple[str, ...] = ()  # free bodies whose poses enter environment_state
    state_joints: tuple[str, ...] = ()  # and scalar joints (a drawer's slide)
    randomizable = False
    integrator = "implicitfast"
    timestep, substeps = scene.TIMESTEP, scene.SUBSTEPS  # a task may trade them; their product is 20 ms
    sleep_tolerance: float | None = None  # MuJoCo's sleeping of resting bodies: off, or its tolerance

    def __init__(self, render_mode: str | None = None, image_size: int | tuple[int, int] = 96,
                 cameras: tuple[str, ...] = scene.CAMERAS, environment_state: bool = False, reward: str = "sparse",
                 randomize: bool = False, render_width: int = 640, render_height: int = 480,
                 terminate_on_success: bool = True, obs_type: str = "pixels_agent_pos"):
        if obs_type not in OBS_TYPES:
            raise UserError(f"unknown obs_type {obs_type!r}; valid: {', '.join(OBS_TYPES)}")
        if render_mode not in (None, "rgb_array"):
            raise UserError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        for cam in cameras:
            if cam not in scene.CAMERAS:
                raise UserError(f"unknown camera {cam!r}; valid: {', '.join(scene.CAMERAS)}")
        if reward not in REWARDS:
            raise UserError(f"unknown reward {reward!r}; valid: {', '.join(REWARDS)}")
        if randomize and not self.randomizable:
            raise UserError(f"{type(self).__name__} has no randomisation option")
        size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        if len(size) != 2 or min(size) < 8:
            raise UserError(f"image_size must be an int or (height, width) of at least 8, got {image_size!r}")
        self._init_kwargs = dict(render_mode=render_mode, image_size=image_size, cameras=cameras,
                                 environment_state=environment_state, reward=reward, randomize=randomize,
                                 render_width=render_width, render_height=render_height,
                                 terminate_on_success=terminate_on_success, obs_type=obs_type)
        if obs_type == "state":
            cameras, environment_state = (), True
        self.render_mode, self.cameras, self.image_size = render_mode, cameras, size
        self.reward_mode, self.randomize = reward, randomize
        self.render_size = (int(render_height), int(render_width))
        self.terminate_on_success = terminate_on_success
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.layout = self._nominal_layout()
        self._build()

        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        obs = {f"pixels_{cam}": spaces.Box(0, 255, (*size, 3), np.uint8) for cam in cameras}
        margin = 0.1  # joint limits are soft: positions may pass them by a little under load
        obs["agent_pos"] = spaces.Box(ACTION_LOW - margin, ACTION_HIGH + margin, dtype=np.float32)
        if environment_state:
            obs["environment_state"] = spaces.Box(-np.inf, np.inf, (len(self.state_names),), np.float32)
        self.observation_space = spaces.Dict(obs)
        self._stages = [False] * len(self.stage_names)
        self._task_state: dict = {}  # a task's own per-episode counters
        self._episode = None  # what replays the episode exactly: see __getstate__

    # ---- the task's parts (subclasses) ----------------------------------------------------------------

    def _nominal_layout(self) -> dict:
        """Sizes, colours, kinds and fixture positions of the default scene (floats and strings)."""
        return {}

    def _random_layout(self, rng: np.random.Generator) -> dict:
        """A layout drawn for ``randomize=True``."""
        raise NotImplementedError

    def _scene(self, layout: dict) -> tuple[str, str, str]:
        """(worldbody objects, assets, extra sections) of the MJCF for ``layout``."""
        raise NotImplementedError

    def _place(self, rng: np.random.Generator) -> None:
        """Set the objects' start poses in ``self.data`` (after the reset to the model's defaults)."""

    def _conditions(self) -> dict[str, bool]:
        """Each stage's geometric condition now."""
        raise NotImplementedError

    def _after_step(self) -> None:
        """Called once per control step before the stages are updated (for conditions that must last)."""

    def _success(self) -> bool:
        return all(self._stages)

    def _dense_terms(self) -> dict[str, float]:
        return {}

    def _extra_info(self) -> dict:
        """Task-specific entries of ``info`` (what the expert reads beyond object poses)."""
        return {}

    # ---- model ----------------------------------------------------------------------------------------

    def _build(self) -> None:
        objects, assets, extra = self._scene(self.layout)
        if not math.isclose(self.timestep * self.substeps, scene.TIMESTEP * scene.SUBSTEPS):
            raise UserError(f"{type(self).__name__}: timestep x substeps must be the 20 ms control period")
        self.model = mujoco.MjModel.from_xml_string(scene.scene_xml(
            objects, assets, extra, self.render_size, self.integrator, self.timestep, self.sleep_tolerance))
        self.data = mujoco.MjData(self.model)
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in (*scene.ARM_JOINTS, "left_finger")])
        self._close_renderers()

    @property
    def state_names(self) -> tuple[str, ...]:
        names = [f"{b}_{c}" for b in self.state_bodies for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        return tuple(names + list(self.state_joints))

    def body_pose(self, name: str) -> np.ndarray:
        """(x, y, z, qw, qx, qy, qz) of a body in the world."""
        b = self.data.body(name)
        return np.concatenate([b.xpos, b.xquat])

    def joint_value(self, name: str) -> float:
        return float(self.data.joint(name).qpos[0])

    # ---- Gymnasium API ---------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = copy.deepcopy(options or {})
        self._episode = {"rng": self.np_random.bit_generator.state, "options": options, "actions": []}
        self._start(options)
        info = self._info(False, False)
        if self.reward_mode != "sparse":  # the start's shaping terms, as each step reports its own
            info.update({f"reward_{k}": v for k, v in self._reward()[1].items()})
        return self._obs(), info

    def _start(self, options: dict) -> None:
        """The start state of an episode, drawn from ``self.np_random``."""
        if self.randomize:
            self.layout = self._random_layout(self.np_random)
            self._build()
        mujoco.mj_resetData(self.model, self.data)
        self._task_state = {}
        self.data.qpos[self._qadr] = scene.HOME
        self.data.qpos[self.model.joint("right_finger").qposadr[0]] = scene.HOME[6]
        self.data.ctrl[:] = scene.HOME
        self._place(self.np_random)
        self._apply_options(options)
        mujoco.mj_forward(self.model, self.data)
        self._stages = [False] * len(self.stage_names)
        self._good_state = self._physics_state()
        self._update_stages()

    def _apply_options(self, options: dict) -> None:
        """``reset(options=...)``: ``object_poses`` {body: (x, y, z, qw, qx, qy, qz)} and ``joints``
        {name: value} (a drawer's slide, or arm joints) override the drawn start."""
        unknown = set(options) - {"object_poses", "joints"}
        if unknown:
            raise UserError(f"unknown reset options {sorted(unknown)}; valid: object_poses, joints")
        for body, pose in options.get("object_poses", {}).items():
            if body not in self.state_bodies:
                raise UserError(f"unknown object {body!r}; valid: {', '.join(self.state_bodies)}")
            self.data.joint(f"{body}_joint").qpos[:] = np.asarray(pose, dtype=np.float64)
        valid = (*self.state_joints, *scene.ARM_JOINTS)
        for name, value in options.get("joints", {}).items():
            if name not in valid:
                raise UserError(f"unknown joint {name!r}; valid: {', '.join(valid)}")
            self.data.joint(name).qpos[0] = float(value)
            if name in scene.ARM_JOINTS:
                self.data.ctrl[scene.ARM_JOINTS.index(name)] = float(value)

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise UserError(f"an action has shape {self.action_space.shape}, got {action.shape}")
        if not np.isfinite(action).all():
            raise UserError(f"the action has a non-finite entry: {action}")
        clipped, unstable = self._advance(action)
        success = self._success()
        reward, terms = self._reward()
        terminated = success and self.terminate_on_success
        info = self._info(clipped, unstable)
        info.update({f"reward_{k}": v for k, v in terms.items()})
        return self._obs(), reward, terminated, unstable, info

    def _advance(self, action: np.ndarray) -> tuple[bool, bool]:
        """One control step of the physics and the stages; (action clipped?, physics blew up?)."""
        if self._episode is not None:
            self._episode["actions"].append(action.copy())
        target = np.clip(action, ACTION_LOW, ACTION_HIGH)
        clipped = bool((target != action).any())
        self.data.ctrl[:] = target
        bad = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        # MuJoCo answers a non-finite acceleration by resetting the data to the model's defaults (and
        # counting a warning); either that or a state gone wild is a blow-up
        unstable = bool(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad
                        or not np.isfinite(self.data.qpos).all() or np.abs(self.data.qvel).max(initial=0) > MAX_QVEL)
        if unstable:
            self._set_physics_state(self._good_state)
        else:
            self._good_state = self._physics_state()
        self._after_step()
        self._update_stages()
        return clipped, unstable

    def render(self):
        if self.render_mode is None:
            return None
        return self._render("top", self.render_size)

    def close(self):
        self._close_renderers()

    # ---- internals -------------------------------------------------------------------------------------

    def _physics_state(self) -> np.ndarray:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def _set_physics_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    def _update_stages(self) -> None:
        cond = self._conditions()
        for i, name in enumerate(self.stage_names):
            if not self._stages[i] and all(self._stages[:i]) and cond[name]:
                self._stages[i] = True

    def _reward(self) -> tuple[float, dict]:
        stage = float(sum(self._stages))
        if self.reward_mode == "sparse":
            return stage, {"stage": stage}
        terms = {"stage": stage, **self._dense_terms()}
        return float(sum(terms.values())), terms

    def _agent_pos(self) -> np.ndarray:
        return self.data.qpos[self._qadr].astype(np.float32)

    def _obs(self) -> dict:
        obs = {f"pixels_{cam}": self._render(cam, self.image_size) for cam in self.cameras}
        obs["agent_pos"] = self._agent_pos()
        if "environment_state" in self.observation_space.spaces:
            obs["environment_state"] = self._environment_state().astype(np.float32)
        return obs

    def _environment_state(self) -> np.ndarray:
        parts = [self.body_pose(b) for b in self.state_bodies] + [[self.joint_value(j)] for j in self.state_joints]
        return np.concatenate(parts) if parts else np.zeros(0)

    def _info(self, clipped: bool, unstable: bool) -> dict:
        return {
            "stages": dict(zip(self.stage_names, self._stages)),
            "stage": int(sum(self._stages)),
            "is_success": bool(self._success()),
            "instruction": self.instruction,
            "agent_pos": self._agent_pos().astype(np.float64),
            "objects": {b: self.body_pose(b) for b in self.state_bodies},
            "joints": {j: self.joint_value(j) for j in self.state_joints},
            "layout": dict(self.layout),
            "action_clipped": clipped,
            "physics_unstable": unstable,
            **self._extra_info(),
        }

    def _render(self, camera: str, size: tuple[int, int]) -> np.ndarray:
        r = self._renderers.get(size)
        if r is None:
            r = self._renderers[size] = mujoco.Renderer(self.model, *size)
        r.update_scene(self.data, camera=camera)
        return r.render()

    def _close_renderers(self) -> None:
        for r in getattr(self, "_renderers", {}).values():
            r.close()
        self._renderers = {}

    def __getstate__(self):
        """Pickle the episode's start (the RNG before its draws, the options) and its actions: replayed on
        load, they give the same state exactly. A copy of MuJoCo's state would not: it leaves out which
        bodies sleep, and restoring it wakes them all."""
        return {"kwargs": self._init_kwargs, "episode": self._episode,
                "np_random": self.np_random.bit_generator.state}

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])
        episode = state["episode"]
        if episode is not None:
            self.np_random.bit_generator.state = episode["rng"]
            self._episode = {**episode, "actions": []}
            self._start(episode["options"])
            for action in episode["actions"]:
                self._advance(action)
        self.np_random.bit_generator.state = state["np_random"]


def yaw_of(quat: np.ndarray) -> float:
    """Heading (rad) of a body's x axis about world z, from its (qw, qx, qy, qz)."""
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

