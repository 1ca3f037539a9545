"""A multi-process vector env whose per-step messaging goes through shared memory and semaphores.

    envs = gym.make_vec("HGAR-PushT-v0", num_envs=8)  # the ids' default vectorization: this class
    envs = ProcessVectorEnv([lambda: gym.make("HGAR-PushT-v0")] * 8)  # any env, wrappers included

Gymnasium's ``AsyncVectorEnv`` sends every action and every step's result through a pipe. For PushT,
whose step takes ~25 us, that messaging is most of the cost: two workers of an env that does nothing
reach 6,500-7,800 steps/s there (``benchmarks/pusht_speed.py``). Here the actions, observations,
rewards and end flags live in shared memory; so do the numbers of a flat ``info`` (its other values are
pickled into a per-worker shared buffer, and strings only when they change); and a step is signalled
by one semaphore each way. Each side waits by polling its semaphore (``acquire(block=False)`` then
``os.sched_yield()``) for up to ``spin_s`` seconds before it sleeps on it, which skips the scheduler's
wake-up latency between back-to-back steps; ``spin_s=0`` always sleeps (for a main process that does
long work between steps, such as a policy forward, spinning workers would only take its CPU for
``spin_s`` per step). Semaphores order the memory on every platform, so no step reads stale data.

Semantics are Gymnasium's (1.x): batched spaces, ``autoreset_mode`` NEXT_STEP (the default), SAME_STEP
or DISABLED, ``reset(seed=int | list, options={"reset_mask": ...})``, infos as arrays with ``_key`` masks,
``call`` / ``get_attr`` / ``set_attr`` / ``render``. An exception in a worker is raised in the main
process with the worker's traceback as a note, and the worker stays usable; a worker that dies is
reported by index and exit code instead of hanging the caller.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import pickle
import time
import traceback
from typing import Any, Callable, NamedTuple, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, create_shared_memory, read_from_shared_memory

from hgar_env.errors import UserError

_STEP, _RESET, _CALL, _SETATTR, _CLOSE = range(5)
_OK, _ERROR = 0, 1
# Per worker, one float64 row of control values: these columns, then the info's numbers.
_CMD, _STATUS, _REWARD, _TERMINATED, _TRUNCATED, _INFO_LEN, _PACKED, _NEW_LAYOUT = range(8)
_CTL = 8
INFO_NUMBERS = 256  # float64 slots per worker for the info's numbers; a larger info is pickled whole
INFO_BYTES = 1 << 16  # pickled bytes per worker; more go through the pipe
_IN_PIPE, _AS_BEFORE = -1, -2  # info lengths: the bytes went through the pipe; the same strings as last time
_DEATH_CHECK_S = 1.0  # how often a sleeping wait checks that the worker is alive
# dtypes that float64 holds exactly; an info number of another dtype makes the info go pickled whole.
_EXACT = frozenset(np.dtype(t) for t in (np.bool_, np.int8, np.int16, np.int32, np.uint8, np.uint16, np.uint32,
                                          np.float16, np.float32, np.float64))
_BIG = 2.0 ** 53


def _wait(sem, spin_s: float, alive: Callable[[], bool] | None = None) -> None:
    """Acquire ``sem``: poll it for up to ``spin_s``, then sleep on it (checking ``alive`` if given)."""
    if spin_s > 0:
        end = time.perf_counter() + spin_s
        while time.perf_counter() < end:
            if sem.acquire(False):
                return
            os.sched_yield()
    while not sem.acquire(timeout=_DEATH_CHECK_S):
        if alive is not None and not alive():
            raise _WorkerDied


class _WorkerDied(Exception):
    pass


# -- the info codec: the numbers of a flat info go through shared memory, the rest is pickled ---------

class _Layout(NamedTuple):
    """How an info packs. fields: (key, offset, kind, shape, size) per key, in order; offset -1 for a
    value that is pickled; kind the scalar's type (float, bool, int, np.float32, ...) or an array's
    dtype; shape None for scalars. width: how many numbers."""

    fields: tuple
    width: int


def _layout(info: dict) -> _Layout | None:
    """How ``info`` packs, or None if it holds a dict (nested infos are pickled whole)."""
    fields, offset = [], 0
    for key, v in info.items():
        if isinstance(v, dict):
            return None
        if isinstance(v, np.ndarray) and v.dtype in _EXACT:
            fields.append((key, offset, v.dtype, v.shape, v.size))
            offset += v.size
        elif type(v) in (float, bool, int) or (isinstance(v, np.generic) and v.dtype in _EXACT):
            fields.append((key, offset, type(v), None, 1))
            offset += 1
        else:
            fields.append((key, -1, None, None, 0))
    return _Layout(tuple(fields), offset) if offset <= INFO_NUMBERS else None


def _pack(info: dict, layout: _Layout, numbers: np.ndarray) -> list | None:
    """Write ``info``'s numbers into ``numbers`` (INFO_NUMBERS,) and return its other values; None if
    ``info`` does not fit ``layout`` (other keys or types, a dict, an int too large for float64)."""
    if len(info) != len(layout.fields):
        return None
    objects = []
    for (key, offset, kind, shape, size), (k, v) in zip(layout.fields, info.items()):
        if k != key:
            return None
        if offset < 0:
            if isinstance(v, dict):
                return None
            objects.append(v)
        elif shape is None:
            if type(v) is not kind or (kind is int and not -_BIG < v < _BIG):
                return None
            numbers[offset] = v
        else:
            if type(v) is not np.ndarray or v.dtype != kind or v.shape != shape:
                return None
            numbers[offset:offset + size] = v.ravel()
    return objects


def _unpack(layout: _Layout, numbers: np.ndarray, objects: list) -> dict:
    """One env's info from its packed form (the inverse of ``_pack``)."""
    info, objects = {}, iter(objects)
    for key, offset, kind, shape, size in layout.fields:
        if offset < 0:
            info[key] = next(objects)
        elif shape is None:
            info[key] = kind(numbers[offset])
        else:
            info[key] = numbers[offset:offset + size].reshape(shape).astype(kind)
    return info


def _unpack_batch(layout: _Layout, numbers: np.ndarray, objects: list[list]) -> dict:
    """The vector info of envs that all packed with ``layout``: what ``VectorEnv._add_info`` gives,
    built one array per key. numbers (num_envs, INFO_NUMBERS)."""
    n, merged, k = len(numbers), {}, 0
    block = numbers[:, :layout.width].copy()  # float64 values are returned as views of this copy
    everyone = np.ones(n, dtype=np.bool_)
    for key, offset, kind, shape, size in layout.fields:
        if offset < 0:
            array = np.empty(n, dtype=object)
            for i in range(n):
                array[i] = objects[i][k]
            k += 1
        else:
            array = block[:, offset] if shape is None else block[:, offset:offset + size].reshape((n, *shape))
            if kind is not float and kind != np.float64:
                array = array.astype(kind)
        merged[key], merged[f"_{key}"] = array, everyone.copy()
    return merged


class ProcessVectorEnv(VectorEnv):
    """``num_envs`` copies of an env, one per process, stepped in parallel (see the module docstring).

    Args:
        env_fns: one callable per sub-env that builds it (picklable under the "spawn" and "forkserver"
            start methods).
        autoreset_mode: Gymnasium's ``AutoresetMode`` (or its string value).
        spin_s: how long each side polls before it sleeps, per wait (seconds; 0 to always sleep).
        context: the multiprocessing start method (None: the platform's default, as Gymnasium does).
        copy: return observations copied out of shared memory (True) or views that the next step
            overwrites (False).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], *,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, spin_s: float = 0.002,
                 context: str | None = None, copy: bool = True):
        if len(env_fns) == 0:
            raise UserError("ProcessVectorEnv needs at least one env_fn")
        if spin_s < 0:
            raise UserError(f"spin_s must be >= 0, got {spin_s}")
        self.num_envs = len(env_fns)
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.spin_s, self.copy = float(spin_s), copy
        self._closed = True  # until the workers run, so that a failed __init__ closes nothing

        dummy = env_fns[0]()
        self.single_observation_space, self.single_action_space = dummy.observation_space, dummy.action_space
        self.metadata = {**dummy.metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode, self.spec = dummy.render_mode, dummy.spec
        dummy.close()
        if not isinstance(self.single_action_space, gym.spaces.Box):
            raise TypeError(f"ProcessVectorEnv supports Box action spaces, got {self.single_action_space}; "
                            "use gymnasium.vector.AsyncVectorEnv for others")
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        ctx = mp.get_context(context)
        n = self.num_envs
        self._obs_memory = create_shared_memory(self.single_observation_space, n, ctx)
        self._obs = read_from_shared_memory(self.single_observation_space, self._obs_memory, n)
        self._act_memory = ctx.RawArray("b", int(np.prod(self.action_space.shape)) * self.action_space.dtype.itemsize)
        self._actions = np.frombuffer(self._act_memory, self.action_space.dtype).reshape(self.action_space.shape)
        self._ctl_memory = ctx.RawArray("d", (_CTL + INFO_NUMBERS) * n)
        self._ctl = np.frombuffer(self._ctl_memory, np.float64).reshape(n, _CTL + INFO_NUMBERS)
        self._layouts = [None] * n  # each worker's info layout, sent when it changes
        self._last_objects = [None] * n  # each worker's last pickled info values
        self._info_memory = ctx.RawArray("B", INFO_BYTES * n)
        self._info_bytes = np.frombuffer(self._info_memory, np.uint8).reshape(n, INFO_BYTES)
        self._cmd = [ctx.Semaphore(0) for _ in range(n)]
        self._done = [ctx.Semaphore(0) for _ in range(n)]
        self._pipes, self._processes = [], []
        for i, fn in enumerate(env_fns):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, name=f"ProcessVectorEnv-{i}", daemon=True,
                            args=(i, fn, child, self._obs_memory, self._act_memory, self._ctl_memory,
                                  self._info_memory, self._cmd[i], self._done[i], self.autoreset_mode, self.spin_s))
            p.start()
            child.close()
            self._pipes.append(parent)
            self._processes.append(p)
        self._closed = False

    # -- the Gymnasium API ------------------------------------------------------------------------

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        self._check_open()
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise UserError(f"reset: {len(seeds)} seeds for num_envs={self.num_envs}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise UserError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) "
                                f"with at least one True, got {mask!r}")
        envs = [i for i in range(self.num_envs) if mask is None or mask[i]]
        infos = self._command(envs, _RESET, [{"seed": seeds[i], "options": options or None} for i in envs])
        return self._observations(), self._merge_infos(envs, infos)

    def step(self, actions):
        self._check_open()
        actions = np.asarray(actions)
        if actions.shape != self.action_space.shape:
            raise UserError(f"step: actions of shape {actions.shape}, expected {self.action_space.shape} "
                            f"(num_envs, *single action shape)")
        if not np.isfinite(actions).all():  # refused before any env steps, so the batch stays in lockstep
            bad = np.flatnonzero(~np.isfinite(actions).reshape(self.num_envs, -1).all(axis=1)).tolist()
            raise UserError(f"step: actions must be finite; envs {bad} are not")
        np.copyto(self._actions, actions, casting="unsafe")
        envs = range(self.num_envs)
        infos = self._merge_infos(envs, self._command(envs, _STEP))
        ctl = self._ctl
        rewards, terminated, truncated = ctl[:, _REWARD].copy(), ctl[:, _TERMINATED] > 0, ctl[:, _TRUNCATED] > 0
        return self._observations(), rewards, terminated, truncated, infos

    def call(self, name: str, *args, **kwargs) -> tuple:
        """``name(*args, **kwargs)`` in every sub-env (an attribute's value if it is not callable)."""
        self._check_open()
        if name in ("reset", "step", "close"):
            raise UserError(f"call({name!r}): use the vector env's own {name}()")
        return tuple(self._command(range(self.num_envs), _CALL, [(name, args, kwargs)] * self.num_envs))

    def get_attr(self, name: str) -> tuple:
        return self.call(name)

    def set_attr(self, name: str, values) -> None:
        """Set ``name`` in every sub-env: one value each (a list or tuple of num_envs), or the same value."""
        self._check_open()
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise UserError(f"set_attr: {len(values)} values for num_envs={self.num_envs}")
        self._command(range(self.num_envs), _SETATTR, [(name, v) for v in values])

    def render(self):
        return self.call("render")

    def close_extras(self, **kwargs) -> None:
        if self._closed:
            return
        self._closed = True
        for i, p in enumerate(self._processes):
            if p.is_alive():
                self._ctl[i, 0] = _CLOSE
                self._cmd[i].release()
        for p in self._processes:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join()
        for pipe in self._pipes:
            pipe.close()

    # -- the messaging -----------------------------------------------------------------------------

    def _command(self, envs, cmd: int, payloads: Sequence | None = None) -> list:
        """Run ``cmd`` in the workers ``envs``; their results in that order: for a step or reset the
        info as (packed?, info or its pickled values), else the return value."""
        for k, i in enumerate(envs):
            self._ctl[i, _CMD] = cmd
            if payloads is not None:
                self._pipes[i].send(payloads[k])
            self._cmd[i].release()
        results, error = [], None
        for i in envs:
            try:
                _wait(self._done[i], self.spin_s, self._processes[i].is_alive)
            except _WorkerDied:
                self.close()
                raise RuntimeError(f"ProcessVectorEnv: worker {i} died "
                                   f"(exit code {self._processes[i].exitcode})") from None
            row = self._ctl[i]
            if row[_STATUS] == _ERROR:
                exc, tb = self._pipes[i].recv()
                exc.add_note(f"in ProcessVectorEnv worker {i}:\n{tb}")
                error = error or exc
                results.append(None)
            elif cmd in (_STEP, _RESET):
                if row[_NEW_LAYOUT]:  # interned, so that equal layouts are one object
                    layout = self._pipes[i].recv()
                    self._layouts[i] = next((seen for seen in self._layouts if seen == layout), layout)
                length = int(row[_INFO_LEN])
                if length != _AS_BEFORE:
                    raw = self._pipes[i].recv_bytes() if length == _IN_PIPE else self._info_bytes[i, :length].tobytes()
                    self._last_objects[i] = pickle.loads(raw) if raw else []
                results.append((bool(row[_PACKED]), self._last_objects[i]))
            else:
                results.append(self._pipes[i].recv())
        if error is not None:
            raise error
        return results

    def _merge_infos(self, envs, infos: list[tuple[bool, Any]]) -> dict:
        """Gymnasium's vector info (``VectorEnv._add_info`` env by env); one array per key at once when
        every env packed its info with the same layout."""
        first = self._layouts[0]
        if (len(envs) == self.num_envs and all(layout is first for layout in self._layouts)
                and all(packed for packed, _ in infos)):
            return _unpack_batch(first, self._ctl[:, _CTL:], [objects for _, objects in infos])
        merged = {}
        for i, (packed, info) in zip(envs, infos):
            if packed:
                info = _unpack(self._layouts[i], self._ctl[i, _CTL:], info)
            merged = self._add_info(merged, info, i)
        return merged

    def _observations(self):
        if not self.copy:
            return self._obs
        if isinstance(self._obs, np.ndarray):
            return self._obs.copy()
        return {k: v.copy() for k, v in self._obs.items()} if isinstance(self._obs, dict) else copy.deepcopy(self._obs)

    def _check_open(self) -> None:
        if self._closed:
            raise gym.error.ClosedEnvironmentError("ProcessVectorEnv: the env is closed")

    def __del__(self):
        if not getattr(self, "_closed", True):
            self.close()


def _worker(index, env_fn, pipe, obs_memory, act_memory, ctl_memory, info_memory, cmd_sem, done_sem,
            autoreset_mode, spin_s):
    """A worker process: wait for a command in its control row, run it on its env, signal back."""
    worker = _Worker(index, env_fn(), pipe, obs_memory, act_memory, ctl_memory, info_memory, autoreset_mode)
    row = worker.row
    while True:
        _wait(cmd_sem, spin_s)
        cmd = int(row[_CMD])
        if cmd == _CLOSE:
            break
        try:
            worker.run(cmd)
            row[_STATUS] = _OK
        except Exception as exc:  # noqa: BLE001 - raised again in the main process
            row[_STATUS] = _ERROR
            try:
                pipe.send((exc, traceback.format_exc()))
            except Exception:  # noqa: BLE001 - an exception that does not pickle
                pipe.send((RuntimeError(repr(exc)), traceback.format_exc()))
        done_sem.release()
    worker.env.close()
    pipe.close()


class _Worker:
    """One worker's env and its views of the shared memory: its action, observation, control row (the
    command, status, reward, flags and the info's numbers) and info bytes."""

    def __init__(self, index, env, pipe, obs_memory, act_memory, ctl_memory, info_memory, autoreset_mode):
        self.index, self.env, self.pipe, self.autoreset_mode = index, env, pipe, autoreset_mode
        obs_space, act_space = env.observation_space, env.action_space
        n = len(ctl_memory) // (_CTL + INFO_NUMBERS)
        self.actions = np.frombuffer(act_memory, act_space.dtype).reshape((n, *act_space.shape))
        self.row = np.frombuffer(ctl_memory, np.float64).reshape(n, _CTL + INFO_NUMBERS)[index]
        self.numbers = self.row[_CTL:]
        self.info_bytes = np.frombuffer(info_memory, np.uint8).reshape(n, INFO_BYTES)[index]
        self.observations = read_from_shared_memory(obs_space, obs_memory, n)  # views, written in place
        self.needs_reset, self.layout, self.last_strings = False, None, None

    def run(self, cmd: int) -> None:
        env, pipe = self.env, self.pipe
        if cmd == _STEP:
            self.step()
        elif cmd == _RESET:
            obs, info = env.reset(**pipe.recv())
            self.needs_reset = False
            _write(self.observations, self.index, obs)
            self.send_info(info)
        elif cmd == _CALL:
            name, args, kwargs = pipe.recv()
            attr = env.get_wrapper_attr(name)
            pipe.send(attr(*args, **kwargs) if callable(attr) else attr)
        elif cmd == _SETATTR:
            name, value = pipe.recv()
            env.set_wrapper_attr(name, value)
            pipe.send(None)

    def step(self) -> None:
        """One step (or the autoreset that replaces it), with Gymnasium's autoreset semantics."""
        env, mode, row = self.env, self.autoreset_mode, self.row
        reward, terminated, truncated = 0.0, False, False
        if self.needs_reset and mode == AutoresetMode.DISABLED:
            raise RuntimeError(f"env {self.index}'s episode has ended: with autoreset_mode DISABLED, reset it "
                               "(options={'reset_mask': ...}) before stepping it again")
        if self.needs_reset:
            obs, info = env.reset()
        else:
            obs, reward, terminated, truncated, info = env.step(self.actions[self.index].copy())
            if mode == AutoresetMode.SAME_STEP and (terminated or truncated):
                final_obs, final_info = obs, info
                obs, info = env.reset()
                info = {"final_obs": final_obs, "final_info": final_info, **info}  # SyncVectorEnv's order
        self.needs_reset = mode != AutoresetMode.SAME_STEP and (terminated or truncated)
        _write(self.observations, self.index, obs)
        row[_REWARD], row[_TERMINATED], row[_TRUNCATED] = reward, terminated, truncated
        self.send_info(info)

    def send_info(self, info) -> None:
        """The info's numbers into the control row; its strings (or a whole info that does not pack)
        pickled into the info bytes, or through the pipe when too long; nothing when unchanged."""
        row, layout = self.row, self.layout
        row[_NEW_LAYOUT] = 0
        objects = _pack(info, layout, self.numbers) if layout is not None else None
        if objects is None:  # a new layout, or an info that does not pack
            new = _layout(info)
            if new is not None and new != layout:
                self.layout = layout = new
                row[_NEW_LAYOUT] = 1
                self.pipe.send(layout)
            objects = _pack(info, layout, self.numbers) if layout is not None else None
        row[_PACKED] = objects is not None
        all_strings = objects is not None and all(type(o) is str for o in objects)
        if all_strings and objects == self.last_strings:
            row[_INFO_LEN] = _AS_BEFORE  # typically an instruction: nothing to pickle
            return
        self.last_strings = objects if all_strings else None
        raw = b"" if objects == [] else pickle.dumps(info if objects is None else objects, pickle.HIGHEST_PROTOCOL)
        if len(raw) <= INFO_BYTES:
            self.info_bytes[:len(raw)] = np.frombuffer(raw, np.uint8)
            row[_INFO_LEN] = len(raw)
        else:
            row[_INFO_LEN] = _IN_PIPE
            self.pipe.send_bytes(raw)


def _write(views, index: int, obs) -> None:
    """obs into row ``index`` of the shared observation views (nested like the space)."""
    if isinstance(views, dict):
        for k, v in views.items():
            _write(v, index, obs[k])
    elif isinstance(views, tuple):
        for v, o in zip(views, obs):
            _write(v, index, o)
    else:
        views[index] = obs


def make(env_id: str, num_envs: int = 1, *, max_episode_steps: int | None = None,
         autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, spin_s: float = 0.002,
         context: str | None = None, copy: bool = True, **env_kwargs) -> ProcessVectorEnv:
    """``num_envs`` workers of the registered ``env_id``: the ``vector_entry_point`` of hgar's ids."""
    import functools

    fn = functools.partial(gym.make, f"hgar_env:{env_id}", max_episode_steps=max_episode_steps, **env_kwargs)
    return ProcessVectorEnv([fn] * num_envs, autoreset_mode=autoreset_mode, spin_s=spin_s, context=context,
                            copy=copy)
