"""Demonstration datasets: zarr in diffusion_policy's replay-buffer layout, and training windows.

Layout of ``<name>.zarr`` (zarr format 2, readable by diffusion_policy's ``ReplayBuffer`` and by any
zarr reader; step ``t`` holds the observation before action ``t`` and the reward after it)::

    data/img            (N, H, W, 3) uint8    top-view image (pixel tasks; ALOHA: the ``top`` camera)
    data/img_left_wrist (N, H, W, 3) uint8    ALOHA: the ``left_wrist`` camera
    data/state          (N, S) float64        the env's ``state`` observation (ALOHA, float32: agent_pos
                                              then environment_state)
    data/agent_pos      (N, 7) float32        ALOHA: joint positions
    data/stage          (N,) int64            ALOHA: stages done before the step
    data/keypoint       (N, 9, 2) float64     T keypoints (PushT family)
    data/action         (N, A) float32
    data/reward         (N,) float64
    meta/episode_ends   (E,) int64            exclusive end index of each episode in data/*
    meta/episode_seeds  (E,) int64            the reset seed of each episode
    meta/episode_success (E,) bool
    meta/episode_instruction (E,) int64   index into the ``instructions`` attribute
    meta/*              (E, ...)              other per-episode arrays (e.g. ``episode_goal_img``)

The root attributes name the format (``format = "hgar-demo"``, ``format_version``), the env id, task,
obs and action conventions, the expert and the hgar version.
"""

from __future__ import annotations

import os
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hgar_env.errors import UserError

FORMAT = "hgar-demo"
FORMAT_VERSION = 1
# Write every chunk, even one equal to the fill value, so that a missing chunk file means damage.
_ALL_CHUNKS = {"write_empty_chunks": True}


class DatasetError(UserError):
    """A dataset file that is missing, truncated, foreign or inconsistent."""


@dataclass
class Demos:
    """A dataset loaded into memory: per-step arrays, episode ends, per-episode arrays, attributes."""

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    meta: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)
    path: str = ""  # where it was loaded from

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def require(self, keys, purpose: str) -> None:
        """Raise DatasetError unless every per-step array in ``keys`` is present."""
        missing = [k for k in keys if k not in self.data]
        if missing:
            raise DatasetError(f"{self.path or 'the dataset'} lacks data/{', data/'.join(missing)}, which {purpose} needs "
                               f"(it holds data/{', data/'.join(sorted(self.data))})")

    def episode(self, i: int) -> dict[str, np.ndarray]:
        start = int(self.episode_ends[i - 1]) if i else 0
        return {k: v[start : int(self.episode_ends[i])] for k, v in self.data.items()}


def write(path: str | os.PathLike, episodes: list[dict[str, np.ndarray]], meta: dict[str, np.ndarray], attrs: dict) -> Path:
    """Write episodes (dicts of per-step arrays) as one dataset, atomically (``write_parts``)."""
    if not episodes:
        raise UserError("no episodes to write")
    keys = episodes[0].keys()
    lengths = [len(ep["action"]) for ep in episodes]
    for i, ep in enumerate(episodes):
        if ep.keys() != keys or any(len(v) != lengths[i] for v in ep.values()):
            raise UserError(f"episode {i} has keys or lengths unlike the others")
    return write_parts(path, {key: [ep[key] for ep in episodes] for key in keys}, np.cumsum(lengths), meta, attrs)


def write_parts(path: str | os.PathLike, data: dict[str, list], episode_ends: np.ndarray, meta: dict[str, np.ndarray],
                attrs: dict) -> Path:
    """Write a dataset whose per-step array ``key`` is its parts ``data[key]`` one after another (NumPy or
    zarr arrays, read one part at a time, so a part can be a whole other dataset's images), atomically: a
    temporary directory beside ``path`` is renamed into place once complete, so a reader never sees half
    a dataset, and a dataset already at ``path`` stays there until the new one is complete."""
    import zarr

    path = Path(path)
    n = int(episode_ends[-1])
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        root = zarr.open_group(tmp, mode="w", zarr_format=2)
        for key, parts in data.items():
            held = sum(part.shape[0] for part in parts)
            if held != n:
                raise UserError(f"data/{key}'s parts hold {held} steps, not {n}")
            shape = (n, *parts[0].shape[1:])
            # chunks of ~100 steps for images (a training batch reads few chunks), whole arrays otherwise
            chunk = (min(n, 100 if len(shape) >= 3 else 100_000), *shape[1:])
            array = root.create_array(f"data/{key}", shape=shape, dtype=parts[0].dtype, chunks=chunk, config=_ALL_CHUNKS)
            at = 0
            for part in parts:
                array[at : at + part.shape[0]] = np.asarray(part[:])
                at += part.shape[0]
        root.create_array("meta/episode_ends", data=np.asarray(episode_ends, dtype=np.int64), config=_ALL_CHUNKS)
        for key, value in meta.items():
            root.create_array(f"meta/{key}", data=np.asarray(value), config=_ALL_CHUNKS)
        root.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, **attrs})
        if path.exists():  # replace: move the old one aside first, so some complete dataset always exists
            old = path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return path


def _open_group(path: Path):
    """The dataset's zarr group and its attributes, after checking that it is one of ours."""
    import zarr

    if not path.exists():
        raise DatasetError(f"{path}: no such dataset")
    try:
        root = zarr.open_group(path, mode="r")
        attrs = dict(root.attrs)
    except Exception as err:  # zarr raises several kinds for a non-zarr directory or file
        raise DatasetError(f"{path}: not a zarr dataset ({err})") from err
    if attrs.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an hgar demonstration dataset (format {attrs.get('format')!r})")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {attrs.get('format_version')} is not {FORMAT_VERSION}")
    return root, attrs


def env_id_of(path: str | os.PathLike) -> str:
    """The registered id of the task a dataset holds, read from its attributes alone (no array is read)."""
    _, attrs = _open_group(Path(path))
    if not attrs.get("env_id"):
        raise DatasetError(f"{path}: the dataset does not say which task it holds; give --task")
    return attrs["env_id"]


def open_arrays(path: str | os.PathLike) -> tuple[dict, dict, dict]:
    """A dataset's attributes and its per-step (``data``) and per-episode (``meta``) arrays as zarr arrays,
    read lazily, after checking that it is ours and that no array or chunk file is missing."""
    path = Path(path)
    root, attrs = _open_group(path)
    try:
        with warnings.catch_warnings():  # zarr skips, with a warning, an entry it cannot read: found below
            warnings.simplefilter("ignore")
            arrays = {f"{g}/{k}": a for g in ("data", "meta") for k, a in root[g].arrays()}
        on_disk = {f"{g}/{d.name}" for g in ("data", "meta") for d in (path / g).iterdir() if d.is_dir()}
    except Exception as err:
        raise DatasetError(f"{path}: unreadable or truncated ({err})") from err
    damaged = sorted(on_disk - set(arrays))
    if damaged:
        raise DatasetError(f"{path}: {', '.join(damaged)} damaged: the array metadata (.zarray) is missing "
                           "or unreadable")
    for name, a in arrays.items():
        # zarr reads a missing chunk file as fill values without complaint: count them instead
        if a.nchunks_initialized != a.nchunks:
            raise DatasetError(f"{path}: {name} lacks {a.nchunks - a.nchunks_initialized} of its "
                               f"{a.nchunks} chunk files (truncated copy?)")
    data = {k[5:]: a for k, a in arrays.items() if k.startswith("data/")}
    meta = {k[5:]: a for k, a in arrays.items() if k.startswith("meta/")}
    if "episode_ends" not in meta or "action" not in data:
        raise DatasetError(f"{path}: missing meta/episode_ends or data/action")
    n = data["action"].shape[0]
    try:
        ends = np.asarray(meta["episode_ends"][:])
    except Exception as err:
        raise DatasetError(f"{path}: meta/episode_ends unreadable ({err})") from err
    if len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != n:
        raise DatasetError(f"{path}: episode_ends do not match the {n} steps stored (truncated?)")
    for key, array in data.items():
        if array.shape[0] != n:
            raise DatasetError(f"{path}: data/{key} has {array.shape[0]} steps, data/action has {n} (truncated?)")
    for key, array in meta.items():
        if array.shape[0] != len(ends):
            raise DatasetError(f"{path}: meta/{key} has {array.shape[0]} rows for {len(ends)} episodes")
    return attrs, data, meta


def load(path: str | os.PathLike, keys=None) -> Demos:
    """Read a dataset into memory, checking that it is ours and complete (``open_arrays``); ``keys``: only
    these per-step arrays (those the dataset lacks are left out: ``Demos.require`` names them)."""
    attrs, data, meta = open_arrays(path)
    try:
        data = {k: np.asarray(a[:]) for k, a in data.items() if keys is None or k in keys or k == "action"}
        meta = {k: np.asarray(a[:]) for k, a in meta.items()}
    except Exception as err:
        raise DatasetError(f"{path}: unreadable or truncated ({err})") from err
    ends = meta.pop("episode_ends")
    return Demos(data=data, episode_ends=ends.astype(np.int64), meta=meta, attrs=attrs, path=str(path))


class Windows:
    """Fixed-offset windows around every step, padded at episode edges (diffusion_policy's sampler).

    ``offsets`` maps a data key to the step offsets to gather, e.g. ``{"img": range(-1, 1)}`` for the
    ``To = 2`` past frames and ``{"action": range(0, 16)}`` for ``H = 16`` future actions. An offset that
    falls outside the episode repeats the episode's first or last step, and ``<key>_is_pad`` marks it.
    Keys of ``meta`` (per-episode arrays) can be asked for with an empty offset list: one row per window.
    Indexing is vectorised NumPy over in-memory arrays, so a batch costs a few fancy-index gathers.
    """

    def __init__(self, demos: Demos, offsets: dict[str, range | list[int]], episodes: np.ndarray | None = None):
        self.demos = demos
        self.offsets = {k: np.asarray(list(v), dtype=np.int64) for k, v in offsets.items()}
        for key in self.offsets:
            if key not in demos.data and key not in demos.meta:
                raise KeyError(f"dataset has no {key!r}; it has {sorted(demos.data) + sorted(demos.meta)}")
        ends = demos.episode_ends
        starts = np.concatenate([[0], ends[:-1]])
        chosen = np.arange(len(ends)) if episodes is None else np.asarray(episodes)
        self._episode = np.concatenate([np.full(ends[e] - starts[e], e) for e in chosen])
        self.index = np.concatenate([np.arange(starts[e], ends[e]) for e in chosen])  # window -> step
        self._start = starts[self._episode]
        self._last = ends[self._episode] - 1

    def __len__(self) -> int:
        return len(self.index)

    def get(self, i) -> dict[str, np.ndarray]:
        """Windows ``i`` (an int or an index array): arrays of shape (len(offsets), ...) or (B, len, ...)."""
        i = np.asarray(i)
        t = self.index[i][..., None]  # (B, 1)
        start, last = self._start[i][..., None], self._last[i][..., None]
        out = {}
        for key, off in self.offsets.items():
            if key in self.demos.meta:
                out[key] = self.demos.meta[key][self._episode[i]]
                continue
            want = t + off  # (B, L)
            out[key] = self.demos.data[key][np.clip(want, start, last)]
            out[f"{key}_is_pad"] = (want < start) | (want > last)
        return out

    def __getitem__(self, i):
        return self.get(i)
