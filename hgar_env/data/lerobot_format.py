"""Our datasets as LeRobotDatasets (codebase v3.0) and back: ``hgar export --format lerobot``, ``hgar import``.

    hgar export --data runs/demos/pusht.zarr --format lerobot --out runs/lerobot/pusht
    hgar import --data runs/lerobot/pusht --out runs/demos/pusht-again.zarr

Both run where the ``lerobot`` package is installed (``pip install -e ".[lerobot]"`` in a venv of its own:
docs/datasets.md, "LeRobot"), and write through its own ``LeRobotDataset`` code, so what is written is what LeRobot
reads. The keys are LeRobot's PushT and ALOHA ones:

| ours | LeRobot | |
|---|---|---|
| ``img`` | ``observation.image`` (PushT), ``observation.images.top`` (ALOHA) | PNG frames, or AV1 video with ``--video`` |
| ``img_left_wrist`` | ``observation.images.left_wrist`` | |
| agent position | ``observation.state`` (float32) | PushT: ``state[:, :2]``; ALOHA: ``agent_pos`` |
| object state | ``observation.environment_state`` (float32) | with ``--env-state`` only: LeRobot policies read every ``observation.*`` key as an input; PushT-M: the block pose, then the goal pose (``goal_state``), which is the episode's |
| ``action`` | ``action`` | |
| ``reward`` | ``next.reward``; ``next.done`` and ``next.success`` on each episode's last frame | |
| the instruction | the frame's task | |

Every other array of ours (``state`` in full precision, ``keypoint``, ``stage``, ``goal_state``) goes in
``hgar.<name>`` columns, which LeRobot policies ignore, and the per-episode arrays (seeds, success, goal
images) and the dataset's attributes in ``meta/hgar.json`` and ``meta/hgar_episodes.npz``. So importing
an export gives the dataset back exactly (with ``--video``, the frames are what the codec kept). A
LeRobotDataset of someone else's (no ``meta/hgar.json``) imports for ``--task``, with its keys checked
against the task's: images, agent position, actions; the object state where it has one.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np

from hgar_env.data import dataset
from hgar_env.errors import MissingInputError, UserError

SIDECAR, EPISODES_FILE = "meta/hgar.json", "meta/hgar_episodes.npz"
STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
THEIR_ENV_STATE = "_environment_state"  # a foreign dataset's object state, joined to the agent's in data/state


def _quiet() -> None:
    """Hugging Face datasets' per-episode progress bars off (ours is the one), and numpy's deprecation of
    the one-element arrays that LeRobot's ``add_frame`` asks for and ``datasets`` turns into scalars."""
    import warnings

    from datasets.utils.logging import disable_progress_bar

    disable_progress_bar()
    warnings.filterwarnings("ignore", message="Conversion of an array with ndim > 0 to a scalar",
                            category=DeprecationWarning)


def lerobot_dataset_class():
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as err:
        raise UserError(f"--format lerobot needs LeRobot: pip install -e \".[lerobot]\" in a venv of its own "
                        f"(docs/datasets.md, LeRobot) ({err})") from None
    return LeRobotDataset


def camera_keys(aloha: bool) -> dict[str, str]:
    """Our image arrays -> LeRobot's image keys."""
    if aloha:
        return {"img": "observation.images.top", "img_left_wrist": "observation.images.left_wrist"}
    return {"img": "observation.image"}


# -- export -------------------------------------------------------------------------------------------
def features(demos: dataset.Demos, aloha: bool, video: bool, env_state: bool, images: bool = True) -> tuple[dict, dict]:
    """(LeRobot features, our array -> (its column, its per-step shape)) for ``demos``."""
    data = demos.data
    feats, columns = {}, {}
    for ours, key in camera_keys(aloha).items():
        if ours in data and images:
            feats[key] = {"dtype": "video" if video else "image", "shape": tuple(data[ours].shape[1:]),
                          "names": ["height", "width", "channel"]}
            columns[ours] = (key, data[ours].shape[1:])
    agent = data["agent_pos"].shape[1] if aloha else 2
    feats[STATE] = {"dtype": "float32", "shape": (agent,), "names": None}
    if env_state:
        goal = 3 if _goal_in_env_state(data, aloha) else 0
        feats[ENV_STATE] = {"dtype": "float32", "shape": (data["state"].shape[1] - agent + goal,), "names": None}
    if aloha:
        columns["agent_pos"] = (STATE, data["agent_pos"].shape[1:])
    for ours, key in (("action", ACTION), ("reward", "next.reward")):
        feats[key] = {"dtype": str(data[ours].dtype), "shape": (int(np.prod(data[ours].shape[1:], dtype=int)),),
                      "names": None}
        columns[ours] = (key, data[ours].shape[1:])
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    for ours, array in sorted(data.items()):  # the rest of ours, in its own dtype, in a fixed order
        if ours not in columns and ours not in camera_keys(aloha):
            key = f"hgar.{ours}"
            feats[key] = {"dtype": str(array.dtype), "shape": (int(np.prod(array.shape[1:], dtype=int)),), "names": None}
            columns[ours] = (key, array.shape[1:])
    return feats, columns


def _goal_in_env_state(data: dict, aloha: bool) -> bool:
    """PushT-M: the environment state holds the goal pose after the block's (a policy must see the goal)."""
    return not aloha and "goal_state" in data


def _frames(demos: dataset.Demos, i: int, feats: dict, columns: dict, aloha: bool, env_state: bool, success: bool):
    """Episode ``i``'s frames as LeRobot's ``add_frame`` takes them."""
    ep = demos.episode(i)
    n = len(ep["action"])
    task = str(demos.attrs.get("instructions", [""])[int(demos.meta["episode_instruction"][i])]) \
        if "episode_instruction" in demos.meta else ""
    agent = ep["agent_pos"] if aloha else ep["state"][:, :2]
    for t in range(n):
        frame = {key: ep[ours][t].reshape(feats[key]["shape"]) if feats[key]["dtype"] not in ("image", "video")
                 else ep[ours][t] for ours, (key, _) in columns.items()}
        frame[STATE] = np.asarray(agent[t], dtype=np.float32)
        if env_state:
            parts = [ep["state"][t, agent.shape[1]:]] + ([ep["goal_state"][t]] if _goal_in_env_state(ep, aloha) else [])
            frame[ENV_STATE] = np.concatenate(parts).astype(np.float32)
        frame["next.done"] = np.array([t == n - 1])
        frame["next.success"] = np.array([t == n - 1 and success])
        frame["task"] = task
        yield frame


def export_lerobot(args) -> str:
    """``args.data`` as a LeRobotDataset in ``args.out`` (written beside it, then renamed); returns its repo id."""
    from tqdm import tqdm

    from hgar_env.data.collect import is_aloha

    LeRobotDataset = lerobot_dataset_class()
    _quiet()
    demos = dataset.load(args.data)
    env_id, task = demos.attrs["env_id"], demos.attrs.get("task", "")
    aloha = is_aloha(env_id)
    repo_id = args.dataset_id or f"hgar/{task or env_id.removeprefix('HGAR-').removesuffix('-v0').lower()}"
    final = Path(args.out)
    if final.exists() and not args.overwrite:
        raise UserError(f"{final} exists; pass --overwrite to replace it")
    feats, columns = features(demos, aloha, args.video, args.env_state, args.images)
    env = gym.make(env_id)
    fps = int(env.metadata["render_fps"])
    env.close()
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        ds = LeRobotDataset.create(repo_id, fps, feats, root=tmp / "dataset", robot_type=env_id,
                                   use_videos=args.video)
        for i in tqdm(range(demos.n_episodes), desc=f"export {env_id}", disable=not args.progress, file=sys.stderr):
            for frame in _frames(demos, i, feats, columns, aloha, args.env_state, bool(demos.meta["episode_success"][i])):
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        images = tmp / "dataset" / "images"  # LeRobot's staging of the PNG frames, empty once embedded
        if images.exists() and not any(p.is_file() for p in images.rglob("*")):
            shutil.rmtree(images)
        sidecar = {"format": "hgar-lerobot", "source": str(args.data), "attrs": demos.attrs,
                   "columns": {ours: [key, list(shape), str(demos.data[ours].dtype)]
                               for ours, (key, shape) in columns.items()}}
        (tmp / "dataset" / SIDECAR).write_text(json.dumps(sidecar, indent=1))
        np.savez(tmp / "dataset" / EPISODES_FILE, **demos.meta)
        if final.exists():  # --overwrite: the old one stays whole until the new one is
            old = final.with_name(f".{final.name}.old")
            os.replace(final, old)
            os.replace(tmp / "dataset", final)
            shutil.rmtree(old)
        else:
            os.replace(tmp / "dataset", final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return repo_id


# -- import -------------------------------------------------------------------------------------------
@dataclass
class ImportArgs:
    """``hgar import``'s options."""

    data: str
    """the LeRobotDataset's root directory (the one holding meta/info.json)"""
    out: str
    """the dataset to write (a .zarr directory, as hgar collect writes)"""
    format: Literal["lerobot"] = "lerobot"
    """lerobot: a LeRobotDataset, codebase v3.0 (pip install -e ".[lerobot]")"""
    task: str | None = None
    """the task its episodes are of (default: the one an hgar export names; needed for any other dataset)"""
    repo_id: str | None = None
    """the dataset's repo id (default: the one in its meta/info.json's directory name)"""
    overwrite: bool = False
    """replace a dataset already at --out"""
    progress: bool = True
    """show a progress bar"""


def _columns(ds, keys: list[str]) -> dict[str, np.ndarray]:
    """Whole columns of the dataset's parquet data in their stored dtypes, read through Arrow (LeRobot's
    item transform and the numpy formatter both turn float64 into float32); image columns decoded from
    their PNG bytes to (N, H, W, 3) uint8, video ones from the videos through LeRobot's decoder."""
    import io

    import pyarrow as pa
    from PIL import Image

    video = [k for k in keys if k in ds.meta.video_keys]
    table = ds.hf_dataset.with_format("arrow", columns=[k for k in keys if k not in video])[:]
    out = {}
    for key in table.column_names:
        column = table.column(key).combine_chunks()
        if key in ds.meta.image_keys:
            out[key] = np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))
                                 for b in column.field("bytes").to_pylist()])
        elif isinstance(column.type, (pa.FixedSizeListType, pa.ListType)):  # a vector per frame
            out[key] = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
        else:
            out[key] = column.to_numpy(zero_copy_only=False)
    if video:
        frames = {k: [] for k in video}
        for i in range(len(ds)):
            item = ds[i]
            for k in video:
                frames[k].append(np.round(item[k].permute(1, 2, 0).numpy() * 255).astype(np.uint8))
        out.update({k: np.stack(v) for k, v in frames.items()})
    return out


def _theirs(ds, env_id: str) -> dict[str, tuple[str, tuple, str]]:
    """A foreign dataset's columns for ``env_id``: ours -> (its key, per-step shape, dtype); a one-line
    error names what the task needs and what the dataset holds."""
    from hgar_env.data.collect import is_aloha

    aloha, feats = is_aloha(env_id), ds.meta.features
    env = gym.make(env_id)
    action_dim, agent_dim = env.action_space.shape[0], (7 if aloha else 2)
    env.close()
    want = {ACTION: [action_dim], STATE: [agent_dim]}
    cameras = camera_keys(aloha)
    if not aloha and "observation.image" not in feats:  # one camera of any name will do for PushT
        named = [k for k in feats if k.startswith("observation.images.")]
        cameras = {"img": named[0]} if len(named) == 1 else cameras
    for key in cameras.values():
        want[key] = None
    bad = [k for k, shape in want.items() if k not in feats or (shape and list(feats[k]["shape"]) != shape)]
    if bad:
        have = ", ".join(f"{k} {list(ft['shape'])}" for k, ft in feats.items() if k.startswith(("observation", "action")))
        need = ", ".join(k + (f" {s}" if s else "") for k, s in want.items())
        raise UserError(f"{ds.root} does not fit {env_id}: it needs {need}; "
                        f"it lacks or differs in {', '.join(bad)} (it holds {have})")
    columns = {ours: (key, tuple(feats[key]["shape"]), "uint8") for ours, key in cameras.items()}
    columns["action"] = (ACTION, (action_dim,), "float32")
    columns["agent_pos" if aloha else "state"] = (STATE, (agent_dim,), "float32")
    if ENV_STATE in feats:
        columns[THEIR_ENV_STATE] = (ENV_STATE, tuple(feats[ENV_STATE]["shape"]), "float32")
    if "next.reward" in feats:
        columns["reward"] = ("next.reward", (), "float64")
    return columns


def import_lerobot(args: ImportArgs) -> Path:
    import hgar_env

    LeRobotDataset = lerobot_dataset_class()
    _quiet()
    root = Path(args.data)
    if not (root / "meta" / "info.json").exists():
        raise MissingInputError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it")
    ds = LeRobotDataset(args.repo_id or f"local/{root.name}", root=root)
    sidecar = json.loads((root / SIDECAR).read_text()) if (root / SIDECAR).exists() else None
    if sidecar is not None:
        attrs = dict(sidecar["attrs"])
        if args.task and hgar_env.env_id(args.task) != attrs["env_id"]:
            raise UserError(f"{root} holds {attrs['env_id']} episodes, not {hgar_env.env_id(args.task)} (--task)")
        columns = {ours: (key, tuple(shape), dtype) for ours, (key, shape, dtype) in sidecar["columns"].items()}
    elif args.task is None:
        raise UserError(f"{root} was not written by hgar export: give the task its episodes are of (--task)")
    else:
        env_id = hgar_env.env_id(args.task)
        attrs = {"env_id": env_id, "task": hgar_env.task_name(env_id), "source": f"LeRobotDataset {ds.repo_id} ({root})"}
        columns = _theirs(ds, env_id)
    raw = _columns(ds, sorted({key for key, _, _ in columns.values()} | {"episode_index"}))
    data = {ours: raw[key].reshape(len(raw[key]), *shape).astype(dtype, copy=False)
            for ours, (key, shape, dtype) in columns.items()}
    if sidecar is None:
        _our_state(data, attrs["env_id"])
    episode = raw["episode_index"]
    if np.any(np.diff(episode) < 0):
        raise UserError(f"{root}: frames are not in episode order")
    lengths = np.diff(np.flatnonzero(np.r_[True, np.diff(episode) != 0, True]))
    if sidecar is not None:
        with np.load(root / EPISODES_FILE) as f:
            meta = {k: f[k] for k in f.files}
    else:
        meta = _their_meta(ds, lengths)
        attrs["instructions"] = meta.pop("instructions")
    ends = np.cumsum(lengths)
    episodes = [{k: v[e - n : e] for k, v in data.items()} for e, n in zip(ends, lengths)]
    attrs = {k: v for k, v in attrs.items() if k not in ("format", "format_version")}
    return dataset.write(out, episodes, meta, attrs)


def _our_state(data: dict, env_id: str) -> None:
    """A foreign dataset's arrays in our conventions: data/state is the agent position then the object
    state where it has one (the agent position alone where not), PushT's keypoints follow from the block
    pose, a PushT-M environment state of 6 is the block pose then the goal's, and a missing reward is 0."""
    from hgar_env import pusht_geometry as geom
    from hgar_env.data.collect import is_aloha

    aloha = is_aloha(env_id)
    agent = data["agent_pos"] if aloha else data.pop("state")
    theirs = data.pop(THEIR_ENV_STATE) if THEIR_ENV_STATE in data else None
    if theirs is not None and not aloha and theirs.shape[1] == 6:  # PushT-M's: the block pose, then the goal's
        theirs, data["goal_state"] = theirs[:, :3], theirs[:, 3:].astype(np.float64)
    parts = [agent] + ([theirs] if theirs is not None else [])
    data["state"] = np.concatenate(parts, axis=1).astype(np.float32 if aloha else np.float64)
    if not aloha and data["state"].shape[1] == 5:
        data["keypoint"] = np.stack([geom.keypoints(tuple(pose)) for pose in data["state"][:, 2:5]])
    data.setdefault("reward", np.zeros(len(data["action"])))


def _their_meta(ds, lengths: np.ndarray) -> dict:
    """Per-episode arrays for a foreign dataset: seeds unknown (-1), success from ``next.success``."""
    ends = np.cumsum(lengths)
    success = np.zeros(len(lengths), bool)
    if "next.success" in ds.meta.features:
        flags = _columns(ds, ["next.success"])["next.success"].reshape(-1)
        success = np.array([flags[e - n : e].any() for e, n in zip(ends, lengths)])
    tasks = _columns(ds, ["task_index"])["task_index"].reshape(-1)
    names = list(ds.meta.tasks.index)
    return {"episode_seeds": np.full(len(lengths), -1, np.int64), "episode_success": success,
            "episode_instruction": tasks[ends - 1].astype(np.int64), "instructions": [str(n) for n in names]}


def import_cli(args: ImportArgs) -> int:
    path = import_lerobot(args)
    demos = dataset.load(path)
    print(f"hgar import: wrote {path} ({demos.n_episodes} episodes, {demos.n_steps} steps of {demos.attrs['env_id']}; "
          f"arrays {', '.join(sorted(demos.data))})")
    print(f"next: hgar pretrain --task {demos.attrs['task']} --data {path}")
    return 0
