"""HGAR-PushT-v0: the literature's PushT (diffusion_policy / gym-pusht dynamics), fast and fixed."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
from pymunk._chipmunk import lib as _cp
from gymnasium import spaces

from hgar_env import pusht_geometry as geom
from hgar_env.errors import UserError
from hgar_env.pusht_render import PushTRenderer

DT = 0.01  # physics step (s): 100 Hz
SUBSTEPS = 10  # physics steps per env step: 10 Hz control
KP, KV = 100.0, 20.0  # the agent's PD gains
TABLE = 512.0
WALL_INNER_LO, WALL_INNER_HI = 7.0, 504.0  # inner faces of the walls (segments at 5 / 506, radius 2)
JAM_TOLERANCE = 2.0  # px the T may reach into a wall before the agent is held back
# A push moves no point of the T faster than this many times the agent's speed (lever of a 76.5 px reach
# over a moment of 3000 at mass 1), which bounds how soon a T away from the walls can reach one.
_LEVER = 3.0
_CONTACT_RANGE = geom.HULL_RADIUS + 15.0 + 1.0  # agent centre to T CoG beyond which they cannot touch
GOAL_POSE = (256.0, 256.0, math.pi / 4)
# attributes that pickling leaves out and rebuilds (pymunk objects, caches)
_REBUILT = ("space", "_agent", "_block", "_renderers")
OBS_TYPES = ("state", "keypoints", "pixels", "pixels_agent_pos")


class PushTEnv(gym.Env):
    """Push a T-shaped block onto a target T with a circular end effector.

    ## Description
    The PushT task of Florence et al. (2021) and Chi et al. (2023), with the dynamics of diffusion_policy's
    ``PushTEnv`` and gym-pusht 0.1.8 reproduced to 1e-6 (a parity test replays gym-pusht's recorded
    trajectories). A kinematic disc (radius 15 px) tracks the commanded position with a PD law
    ``acc = 100 (target - pos) - 20 vel`` at 100 Hz, 10 physics steps per env step. The T (mass 1,
    moment 3000) has no inertia between pushes (pymunk damping 0), so it moves only while pushed. Units
    are workspace pixels; the table is 512 x 512, walls stand at 5 and 506.

    Differences from the peers, all away from their dynamics in free space: actions are clipped to the
    table and the agent stays on it; the T cannot be squeezed through a wall (when a push would drive it
    more than 2 px into a wall the agent is held back for that physics step); observations always lie in
    ``observation_space``; ``render()`` returns None without a render mode; ``reset_to_state`` gives the
    state asked for; the success threshold is an argument.

    ## Action Space
    ``Box(0, 512, (2,), float32)``: the absolute target position (x, y) of the agent, px. Values outside
    are clipped; NaN, inf or a wrong shape raise ``ValueError``.

    ## Observation Space
    ``obs_type`` selects one of:

    | obs_type | content |
    |---|---|
    | ``state`` | ``Box(5,) float64``: agent x, agent y, block x, block y (px, 0..512), block angle (rad, 0..2 pi) |
    | ``keypoints`` | ``Box(20,) float64``: 9 T keypoints (8 rectangle corners, bar then stem, and the centre of gravity) then the agent, (x, y) each, px; T points within 121 px of the table (a reset may leave the T over a wall) |
    | ``pixels`` | ``Box(H, W, 3) uint8``: top view, the goal T in green, default 96 x 96 |
    | ``pixels_agent_pos`` | ``Dict(pixels, agent_pos=Box(2,) float64)`` |

    The block pose is that of its body origin, the midpoint of the bar's bottom edge.

    ## Rewards
    ``reward = clip(coverage / success_threshold, 0, 1)``, with ``coverage = area(goal T & block T) /
    area(goal T)`` computed exactly. ``info["reward_coverage"]`` holds the one term.

    ## Starting State
    Agent x, y ~ integers(50, 450); block x, y ~ integers(100, 400); block angle ~ uniform(-pi, pi), from
    ``self.np_random``, set in the peers' order (position before angle, so the block origin moves with the
    rotation about the centre of gravity). ``reset(options={"reset_to_state": [ax, ay, bx, by, angle]})``
    sets exactly that state instead (``"agent_vel": (vx, vy)`` also sets the agent's velocity, px/s).

    ## Episode End
    Terminated when coverage > ``success_threshold`` (``info["is_success"]``); truncated after 300 steps
    (the registered time limit).

    ## Arguments
    ``obs_type`` ("state"), ``render_mode`` (None or "rgb_array"), ``success_threshold`` (0.95),
    ``observation_width`` / ``observation_height`` (96), ``render_width`` / ``render_height`` (512).

    ## Info
    ``coverage``, ``is_success``, ``reward_coverage``, ``agent_pos``, ``agent_vel``, ``block_pose``
    (x, y px, angle rad), ``goal_pose``: angles in [0, 2 pi), the convention of the ``state``
    observation (and of diffusion_policy's PushT), ``instruction``, ``wall_holds`` (physics steps in which the agent was
    held back from squeezing the T into a wall).

    ## Version History
    - v0: initial release.

    ## Example
    >>> import gymnasium as gym, hgar_env
    >>> env = gym.make("HGAR-PushT-v0", obs_type="pixels_agent_pos")
    >>> obs, info = env.reset(seed=0)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    instruction = "Push the gray T block onto the green target T."

    def __init__(
        self,
        obs_type: str = "state",
        render_mode: str | None = None,
        success_threshold: float = 0.95,
        observation_width: int = 96,
        observation_height: int = 96,
        render_width: int = 512,
        render_height: int = 512,
    ):
        if obs_type not in OBS_TYPES:
            raise UserError(f"unknown obs_type {obs_type!r}; valid: {', '.join(OBS_TYPES)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise UserError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        if not 0.0 < success_threshold <= 1.0:
            raise UserError(f"success_threshold must lie in (0, 1], got {success_threshold}")
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.success_threshold = float(success_threshold)
        self._obs_size = (int(observation_width), int(observation_height))
        self._render_size = (int(render_width), int(render_height))
        self._renderers: dict[tuple[int, int], PushTRenderer] = {}
        self.goal_pose = GOAL_POSE
        if obs_type.startswith("pixels"):
            self._renderer(self._obs_size)  # validates the size now, not at the first reset
        self.action_space = spaces.Box(0.0, TABLE, shape=(2,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self.space = None
        self._episode_actions = None

    # -- spaces and observations ----------------------------------------------------------------------
    def _make_observation_space(self) -> spaces.Space:
        w, h = self._obs_size
        pixels = spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8)
        agent_pos = spaces.Box(0.0, TABLE, shape=(2,), dtype=np.float64)
        if self.obs_type == "state":
            return spaces.Box(
                np.zeros(5), np.array([TABLE] * 4 + [2 * math.pi]), dtype=np.float64
            )
        if self.obs_type == "keypoints":
            reach = geom.KEYPOINT_REACH
            low = np.array([-reach] * 18 + [0.0] * 2)
            high = np.array([TABLE + reach] * 18 + [TABLE] * 2)
            return spaces.Box(low, high, dtype=np.float64)
        if self.obs_type == "pixels":
            return pixels
        return spaces.Dict({"pixels": pixels, "agent_pos": agent_pos})

    def _get_obs(self):
        ax, ay = self._agent_xy
        if self.obs_type == "state":
            bx, by, ba = self._block_pose
            return np.array((ax, ay, bx, by, ba % (2 * math.pi)), dtype=np.float64)
        if self.obs_type == "keypoints":
            return np.array((*geom.keypoints(self._block_pose), (ax, ay)), dtype=np.float64).ravel()
        pixels = self._renderer(self._obs_size).frame(self._block_pose, self._agent_xy)
        if self.obs_type == "pixels":
            return pixels
        return {"pixels": pixels, "agent_pos": np.array((ax, ay), dtype=np.float64)}

    def _get_info(self) -> dict:
        cov = self._coverage
        return {
            "coverage": cov,
            "is_success": cov > self.success_threshold,
            "reward_coverage": self._reward(cov),
            "agent_pos": np.array(self._agent_xy),
            "agent_vel": np.array(self._agent_v),
            "block_pose": np.array((*self._block_pose[:2], self._block_pose[2] % (2 * math.pi))),
            "goal_pose": np.array(self.goal_pose),
            "instruction": self.instruction,
            "wall_holds": self._wall_holds,
        }

    def _reward(self, cov: float) -> float:
        return min(max(cov / self.success_threshold, 0.0), 1.0)

    def _renderer(self, size: tuple[int, int]) -> PushTRenderer:
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._renderers[size] = PushTRenderer(*size)
        renderer.set_goal(self.goal_pose)
        return renderer

    # -- simulation -----------------------------------------------------------------------------------
    def _build_space(self) -> None:
        """A fresh pymunk space, built in the peers' order (parity depends on it, see docs/reference.md)."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        for a, b in (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))):
            space.add(pymunk.Segment(space.static_body, a, b, 2))
        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent.position = (256, 400)
        agent_shape = pymunk.Circle(agent, 15)
        # The peers' moment counts the bar twice (a quirk kept for parity): 2 * 1500 = 3000.
        block = pymunk.Body(1.0, 2 * pymunk.moment_for_poly(1.0, geom.BAR))
        bar, stem = pymunk.Poly(block, geom.BAR), pymunk.Poly(block, geom.STEM)
        block.center_of_gravity = (bar.center_of_gravity + stem.center_of_gravity) / 2
        block.angle = 0.0
        block.position = (256, 300)
        # pymunk 7 resolves simultaneous contacts in the reverse order of pymunk 6: adding the T first
        # reproduces the peers' contact order.
        space.add(block, bar, stem)
        space.add(agent, agent_shape)
        self.space, self._agent, self._block = space, agent, block

    def _set_state(self, state, exact: bool) -> None:
        ax, ay, bx, by, angle = (float(s) for s in state)
        self._agent.position = (ax, ay)
        if exact:  # angle first: rotating about the CoG would otherwise move the origin away
            self._block.angle = angle
            self._block.position = (bx, by)
        else:
            self._block.position = (bx, by)
            self._block.angle = angle
        self.space.step(DT)  # as the peers: moves nothing, but the solver caches depend on it
        self._agent_xy = tuple(self._agent.position)
        self._agent_v = (0.0, 0.0)
        self._t_state = self._read_t()

    def _read_block(self) -> None:
        angle, x, y = self._t_state[:3]
        self._block_pose = (x, y, angle)
        if self._block_pose != self._coverage_pose:  # the T moves only while pushed
            self._coverage = geom.coverage(self._block_pose, self.goal_pose)
            self._coverage_pose = self._block_pose

    def _simulate(self, tx: float, ty: float) -> None:
        """10 physics steps of PD tracking towards (tx, ty); the hot path of ``step``.

        It calls Chipmunk through pymunk's cffi module: pymunk's Python wrappers cost more than the
        physics itself for a scene this small (about 2 us against 0.4 us per physics step). The agent
        is kinematic, so its path over the env step is known before the physics runs; when that path
        cannot touch the T, or the T cannot reach a wall in this step, the physics runs unwatched.
        Otherwise every physics step is checked, and one that would drive the T more than
        ``JAM_TOLERANCE`` into a wall is undone, with the agent held where it was for the rest of the
        env step (the T between it and the wall stops it, as it would stop a finger).
        """
        path = _agent_path(self._agent_xy, self._agent_v, tx, ty)
        t_state = self._t_state  # (angle, x, y, vx, vy, w) of the T; unchanged while it is untouched
        cx, cy = _cog(t_state)
        at_rest = t_state[3] == 0.0 and t_state[4] == 0.0 and t_state[5] == 0.0
        untouched = at_rest and all((nx - cx) ** 2 + (ny - cy) ** 2 > _CONTACT_RANGE**2 for _, _, nx, ny in path)
        if not untouched:
            # How far any point of the T can move in this step: pushed by the agent, or carrying on.
            travel = sum(abs(vx) + abs(vy) for vx, vy, _, _ in path) * DT
            carried = (abs(t_state[3]) + abs(t_state[4]) + abs(t_state[5]) * geom.HULL_RADIUS) * DT
            clearance = min(cx - WALL_INNER_LO, WALL_INNER_HI - cx, cy - WALL_INNER_LO, WALL_INNER_HI - cy)
            if clearance - geom.HULL_RADIUS - _LEVER * travel - carried <= JAM_TOLERANCE:
                self._simulate_near_wall(tx, ty)
                return
        step, set_velocity = _cp.cpSpaceStep, _cp.cpBodySetVelocity
        space, agent = self.space._space, self._agent._body
        for vx, vy, _, _ in path:
            set_velocity(agent, (vx, vy))
            step(space, DT)
        vx, vy, nx, ny = path[-1]
        self._agent_xy, self._agent_v = (nx, ny), (vx, vy)
        if not untouched:
            self._t_state = self._read_t()

    def _simulate_near_wall(self, tx: float, ty: float) -> None:
        """``_simulate`` when the T may be pushed into a wall: check every physics step."""
        step, set_velocity = _cp.cpSpaceStep, _cp.cpBodySetVelocity
        space, agent = self.space._space, self._agent._body
        kp, kv, dt = KP, KV, DT
        px, py = self._agent_xy
        vx, vy = self._agent_v
        t_state = self._t_state
        held = False
        for _ in range(SUBSTEPS):
            if not held:  # once held, the agent stays where it was stopped until the next action
                vx = vx + (kp * (tx - px) + kv * (0.0 - vx)) * dt
                vy = vy + (kp * (ty - py) + kv * (0.0 - vy)) * dt
                vx, nx = _stay_on_table(px, vx)
                vy, ny = _stay_on_table(py, vy)
                set_velocity(agent, (vx, vy))
            step(space, dt)
            new_state = self._read_t()
            if not _deeper(new_state, t_state):
                t_state = new_state
                if not held:
                    px, py = nx, ny
                continue
            # Jammed between the agent and a wall: undo this physics step, hold T and agent still.
            t_state = t_state[:3] + (0.0, 0.0, 0.0)
            self._restore_t(t_state)
            _cp.cpBodySetPosition(agent, (px, py))
            set_velocity(agent, (0.0, 0.0))
            vx = vy = 0.0
            self._wall_holds += not held
            held = True
        self._agent_xy, self._agent_v, self._t_state = (px, py), (vx, vy), t_state

    def _read_t(self) -> tuple[float, float, float, float, float, float]:
        body = self._block._body
        p, v = _cp.cpBodyGetPosition(body), _cp.cpBodyGetVelocity(body)
        return (_cp.cpBodyGetAngle(body), p.x, p.y, v.x, v.y, _cp.cpBodyGetAngularVelocity(body))

    def _restore_t(self, state) -> None:
        body = self._block._body
        angle, x, y, vx, vy, w = state
        _cp.cpBodySetAngle(body, angle)  # angle first, so the origin lands where it was
        _cp.cpBodySetPosition(body, (x, y))
        _cp.cpBodySetVelocity(body, (vx, vy))
        _cp.cpBodySetAngularVelocity(body, w)

    # -- Gymnasium API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        # What replays this episode exactly (see __getstate__): the RNG before the draws, the options and
        # the actions applied since.
        self._episode_rng = self.np_random.bit_generator.state
        self._episode_options = options
        self._episode_actions = []
        self._start_episode(options)
        return self._get_obs(), self._get_info()

    def _start_episode(self, options: dict) -> None:
        self._build_space()
        state = options.get("reset_to_state")
        if state is not None:
            state = np.asarray(state, dtype=np.float64)
            if state.shape != (5,) or not np.all(np.isfinite(state)):
                raise UserError(
                    "reset_to_state must be 5 finite numbers [agent_x, agent_y, block_x, block_y, "
                    f"block_angle], got {options['reset_to_state']!r}"
                )
            self._set_state(state, exact=True)
            if options.get("agent_vel") is not None:
                vx, vy = (float(v) for v in options["agent_vel"])
                self._agent.velocity = (vx, vy)
                self._agent_v = (vx, vy)
        else:
            rng = self.np_random
            drawn = (
                rng.integers(50, 450),
                rng.integers(50, 450),
                rng.integers(100, 400),
                rng.integers(100, 400),
                rng.uniform(-math.pi, math.pi),
            )
            self._set_state(drawn, exact=False)
        self._reset_goal(options)
        self._coverage_pose = None
        self._wall_holds = 0
        self._read_block()

    def __getstate__(self) -> dict:
        """Pickle without the pymunk space: its contact caches do not survive pymunk's own pickling,
        so the episode is rebuilt on load by replaying its reset and actions, which is exact."""
        state = {k: v for k, v in self.__dict__.items() if k not in _REBUILT}
        state["_rng_now"] = self.np_random.bit_generator.state if self._np_random is not None else None
        return state

    def __setstate__(self, state: dict) -> None:
        rng_now = state.pop("_rng_now")
        self.__dict__.update(state)
        self._renderers, self.space = {}, None
        if rng_now is None:
            return
        if getattr(self, "_episode_actions", None) is not None:
            self.np_random.bit_generator.state = self._episode_rng
            self._start_episode(self._episode_options)
            for tx, ty in self._episode_actions:
                self._wall_holds = 0
                self._simulate(tx, ty)
                self._read_block()
        self.np_random.bit_generator.state = rng_now

    def close(self) -> None:
        """Frees the physics space (``reset`` builds a new one). pymunk frees a space through a finaliser that
        fails at interpreter shutdown, printing a traceback, if the space is still alive then; a closed env
        holds none."""
        self.space = self._agent = self._block = None
        super().close()

    def _reset_goal(self, options: dict) -> None:
        """The fixed goal of PushT; PushT-M draws one per episode."""

    def step(self, action):
        if self.space is None:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(action, dtype=np.float64)
        if act.shape != (2,):
            raise UserError(f"action must have shape (2,) (target x, y in px), got shape {act.shape}")
        tx, ty = float(act[0]), float(act[1])
        if not (math.isfinite(tx) and math.isfinite(ty)):
            raise UserError(f"action must be finite, got {action!r}")
        tx, ty = min(max(tx, 0.0), TABLE), min(max(ty, 0.0), TABLE)
        self._episode_actions.append((tx, ty))
        self._wall_holds = 0
        self._simulate(tx, ty)
        self._read_block()
        info = self._get_info()
        return self._get_obs(), info["reward_coverage"], info["is_success"], False, info

    def render(self):
        if self.render_mode is None:
            return None
        if self.space is None:
            raise RuntimeError("call reset() before render()")
        return self._renderer(self._render_size).frame(self._block_pose, self._agent_xy)

    def goal_image(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The target alone: the T at the goal pose on the empty table (observation size by default)."""
        size = (width or self._obs_size[0], height or self._obs_size[1])
        return self._renderer(size).target_image(self.goal_pose)


def _deeper(new_state, old_state) -> bool:
    """Whether a physics step drove the T beyond the jam tolerance into a wall, and deeper than before."""
    pen = geom.wall_penetration(new_state[1], new_state[2], new_state[0], WALL_INNER_LO, WALL_INNER_HI)
    if pen <= JAM_TOLERANCE:
        return False
    return pen > geom.wall_penetration(old_state[1], old_state[2], old_state[0], WALL_INNER_LO, WALL_INNER_HI)


def _cog(t_state) -> tuple[float, float]:
    """World position of the T's centre of gravity, from (angle, x, y, ...) of its origin."""
    angle, x, y = t_state[:3]
    return x - math.sin(angle) * geom.COG[1], y + math.cos(angle) * geom.COG[1]


def _agent_path(xy, v, tx: float, ty: float) -> list[tuple[float, float, float, float]]:
    """(vx, vy, x, y) of the kinematic agent after each physics step of one env step.

    The peers' PD update, term for term, so that the floats agree bit for bit; a kinematic body then
    moves by exactly v * dt.
    """
    (px, py), (vx, vy) = xy, v
    path = []
    for _ in range(SUBSTEPS):
        vx = vx + (KP * (tx - px) + KV * (0.0 - vx)) * DT
        vy = vy + (KP * (ty - py) + KV * (0.0 - vy)) * DT
        nx, ny = px + vx * DT, py + vy * DT
        if not (0.0 <= nx <= TABLE and 0.0 <= ny <= TABLE):
            vx, nx = _stay_on_table(px, vx)
            vy, ny = _stay_on_table(py, vy)
        px, py = nx, ny
        path.append((vx, vy, px, py))
    return path


def _stay_on_table(p: float, v: float) -> tuple[float, float]:
    """Limit a velocity so that one physics step keeps the coordinate in [0, TABLE]."""
    n = p + v * DT
    if 0.0 <= n <= TABLE:
        return v, n
    edge = 0.0 if n < 0.0 else TABLE
    v = (edge - p) / DT
    n = p + v * DT
    while n < 0.0 or n > TABLE:  # rounding may land one ulp outside
        v = math.nextafter(v, -v if v else 0.0)
        n = p + v * DT
    return v, n
