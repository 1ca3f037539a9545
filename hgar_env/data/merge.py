"""``hgar merge``: several demonstration datasets pooled into one, for training on all of them at once.

    hgar merge --data runs/demos/pusht-m2000.zarr runs/demos/pusht1000.zarr --task pusht-m --out runs/demos/pusht-pooled.zarr

The datasets must hold one task, except that PushT's episodes enter a PushT-M dataset as what they are: PushT-M
episodes whose goal is PushT's fixed one (``hgar_env.pusht.GOAL_POSE``; the same dynamics, the same target
drawn in the image), with that goal as their ``goal_state``, goal image and instruction. The pooled dataset
keeps the per-step arrays every source has (and says which it leaves out), one ``meta/episode_source`` per
episode naming its source (``attrs["sources"]``: path, env id, episodes, the expert's figures), and each
source's seeds; the same episode twice (one env, one seed, in two sources) is refused. Arrays are copied one
source at a time, so pooling datasets of images needs the memory of one source's images, not of all.
"""

from __future__ import annotations

import json

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_env.data import dataset
from hgar_env.errors import UserError


@dataclass
class MergeArgs:
    """``hgar merge``'s options."""

    data: list[str]
    """the datasets to pool (two or more, written by hgar collect or hgar import)"""
    out: str
    """the pooled dataset's path"""
    task: str | None = None
    """the pooled dataset's task (default: the first dataset's); pusht-m also takes PushT datasets"""
    overwrite: bool = False
    """replace a dataset already at --out (it stays in place until the new one is complete)"""

    def __post_init__(self):
        if len(self.data) < 2:
            raise UserError(f"--data needs two or more datasets to pool, got {len(self.data)}")
        paths = [str(Path(p).resolve()) for p in self.data]
        if len(set(paths)) < len(paths):
            raise UserError("--data names one dataset twice")
        if str(Path(self.out).resolve()) in paths:
            raise UserError(f"--out {self.out} is one of the datasets being pooled")
        if self.task is not None:
            hgar_env.env_id(self.task)  # UserError naming the valid tasks


class _Source:
    """One dataset, read lazily; ``join`` makes it what it gives the pooled dataset (a PushT one, PushT-M's)."""

    def __init__(self, path: str):
        self.path = path
        self.attrs, self.data, self.meta = dataset.open_arrays(path)
        self.env_id = self.attrs.get("env_id")
        self.ends = np.asarray(self.meta["episode_ends"][:], dtype=np.int64)
        self.instructions = list(self.attrs.get("instructions") or [""])

    def join(self, env_id: str) -> None:
        """Check that this dataset's episodes belong in a dataset of ``env_id``; PushT's get PushT-M's goal."""
        if self.env_id == env_id:
            return
        if not (self.env_id == hgar_env.TASKS["pusht"] and env_id == hgar_env.TASKS["pusht-m"]):
            raise dataset.DatasetError(f"{self.path} holds {self.env_id} demonstrations, which cannot join a {env_id} "
                                       "dataset (only PushT's join PushT-M's, as episodes with PushT's goal)")
        self._pusht_m_goal()

    def _pusht_m_goal(self) -> None:
        """PushT's fixed goal as a PushT-M dataset stores a goal: per step, per episode, and in words."""
        from hgar_env.pusht import GOAL_POSE

        size = int(self.attrs.get("obs_size", 96))
        env = gym.make(hgar_env.TASKS["pusht-m"], observation_width=size, observation_height=size).unwrapped
        env.reset(seed=0, options={"goal_pose": GOAL_POSE})  # the env's own goal pose, angle in [0, 2 pi)
        self.data = {**self.data, "goal_state": np.broadcast_to(np.array(env.goal_pose), (int(self.ends[-1]), 3))}
        if "img" in self.data:
            self.meta = {**self.meta, "episode_goal_img": np.broadcast_to(env.goal_image(), (len(self.ends), size, size, 3))}
        self.instructions = [env.instruction]
        self.meta = {**self.meta, "episode_instruction": np.zeros(len(self.ends), dtype=np.int64)}
        env.close()

    def summary(self) -> dict:
        return {"path": self.path, "env_id": self.env_id, "episodes": len(self.ends),
                "expert_stats": self.attrs.get("expert_stats"), "action_noise": self.attrs.get("action_noise")}


def merge(paths: list[str], out: str | Path, task: str | None = None, overwrite: bool = False) -> dict:
    """Pool the datasets at ``paths`` into one at ``out`` (see the module docstring); returns what was
    pooled: episodes, steps, the arrays kept and those left out."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it, or another --out")
    sources = [_Source(p) for p in paths]
    env_id = hgar_env.env_id(task) if task else sources[0].env_id
    for s in sources:
        s.join(env_id)
    _check_compatible(sources)
    keys = sorted(set.intersection(*(set(s.data) for s in sources)))
    dropped = sorted(set.union(*(set(s.data) for s in sources)) - set(keys))
    meta_keys = sorted(set.intersection(*(set(s.meta) for s in sources)) - {"episode_ends", "episode_instruction"})
    instructions = sorted({text for s in sources for text in s.instructions})
    meta = {k: np.concatenate([np.asarray(s.meta[k][:]) for s in sources]) for k in meta_keys}
    meta["episode_instruction"] = np.concatenate([
        np.array([instructions.index(s.instructions[i]) for i in np.asarray(s.meta["episode_instruction"][:])], dtype=np.int64)
        if "episode_instruction" in s.meta else np.full(len(s.ends), instructions.index(s.instructions[0]))
        for s in sources])
    meta["episode_source"] = np.concatenate([np.full(len(s.ends), i, dtype=np.int64) for i, s in enumerate(sources)])
    offsets = np.cumsum([0] + [int(s.ends[-1]) for s in sources[:-1]])
    ends = np.concatenate([s.ends + o for s, o in zip(sources, offsets)])
    attrs = {**sources[0].attrs, "env_id": env_id, "task": hgar_env.task_name(env_id), "instructions": instructions,
             "env_version": gym.spec(env_id).version, "sources": [s.summary() for s in sources],
             "expert_stats": _pooled_stats(sources)}
    attrs.pop("action_noise", None)  # clean and DART demonstrations pool; each source's is in "sources"
    if any(s.attrs.get("action_noise") for s in sources) and len({json.dumps(s.attrs.get("action_noise")) for s in sources}) == 1:
        attrs["action_noise"] = sources[0].attrs["action_noise"]
    dataset.write_parts(out, {k: [s.data[k] for s in sources] for k in keys}, ends, meta, attrs)
    return {"episodes": len(ends), "steps": int(ends[-1]), "arrays": keys, "dropped": dropped, "env_id": env_id}


def _check_compatible(sources: list[_Source]) -> None:
    """One image size, one scene setting, the same arrays' shapes, and no episode twice."""
    for name in ("obs_size", "randomize"):
        values = {s.attrs.get(name) for s in sources}
        if len(values) > 1:
            raise dataset.DatasetError(f"the datasets differ in {name} ({', '.join(map(str, values))}): "
                                       "collect them alike to pool them")
    for key in set.intersection(*(set(s.data) for s in sources)):
        shapes = {(s.data[key].shape[1:], np.dtype(s.data[key].dtype).str) for s in sources}
        if len(shapes) > 1:
            raise dataset.DatasetError(f"data/{key} differs in shape or type between the datasets: {sorted(shapes)}")
    seen: dict[tuple[str, int], str] = {}
    for s in (s for s in sources if "episode_seeds" in s.meta):  # an imported dataset may have none
        for seed in np.asarray(s.meta["episode_seeds"][:]).tolist():
            where = seen.setdefault((s.env_id, seed), s.path)
            if where != s.path:
                raise dataset.DatasetError(f"{where} and {s.path} both hold the {s.env_id} episode of "
                                           f"seed {seed}: pooling would train on it twice (collect the later one from a --seed-start "
                                           "past the seeds the first played, which hgar collect prints)")


def _pooled_stats(sources: list[_Source]) -> dict:
    """The experts' figures over all the sources' played episodes (each source's are in ``sources``)."""
    stats = [s.attrs.get("expert_stats") or {} for s in sources]
    if not all("episodes_played" in st for st in stats):
        return {}
    played = sum(st["episodes_played"] for st in stats)

    def mean(key: str) -> float:  # over the played episodes
        return sum(st[key] * st["episodes_played"] for st in stats) / played

    return {"episodes_played": played, "success_rate": mean("success_rate"), "mean_score": mean("mean_score"),
            "collect_seconds": round(sum(st.get("collect_seconds", 0.0) for st in stats), 1)}


def cli(args: MergeArgs) -> int:
    done = merge(args.data, args.out, args.task, args.overwrite)
    print(f"wrote {args.out}: {done['episodes']} episodes, {done['steps']} steps of {done['env_id']} from "
          f"{len(args.data)} datasets")
    if done["dropped"]:
        print(f"left out data/{', data/'.join(done['dropped'])}: not in every dataset")
    print(f"next: hgar pretrain --task {hgar_env.task_name(done['env_id'])} --data {args.out}")
    return 0
