"""``hgar export``: one of our datasets in a community format, for the tools that read it.

    hgar export --data runs/demos/pusht.zarr --format minari --out runs/minari
    MINARI_DATASETS_PATH=runs/minari python -c "import minari; d = minari.load_dataset('hgar/pusht/expert-v0')"

Minari (``pip install -e ".[minari]"``): a Minari dataset whose env spec is ours, so that
``recover_environment()`` makes the registered env (``import hgar_env`` registers the ids; gymnasium
imports the entry point itself). A Minari episode holds T + 1 observations (the first and the one after
the last action) where ours stores the T seen before each action, and any of the env's observation types
(``--obs-type``). So each episode is replayed in the env from its seed with its recorded actions: the envs
are deterministic, the replay is the episode, and one that does not end as the recording did (another
length, or success where it had none) is refused with the episode named. The dataset is written beside
its place and renamed into it when complete.

LeRobot (``--format lerobot``): a LeRobotDataset v3.0 written by LeRobot's own code; ``hgar import``
reads it back (``hgar_env.data.lerobot_format``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import gymnasium as gym
import numpy as np

from hgar_env.errors import UserError



@dataclass
class ExportArgs:
    """``hgar export``'s options."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("data", "format", "out", "overwrite")

    data: str
    """the dataset to export (written by hgar collect)"""
    format: Literal["minari", "lerobot"] = "minari"
    """minari: a Minari dataset (the minari extra); lerobot: a LeRobotDataset v3.0 (the lerobot extra, in a venv of its own)"""
    out: str | None = None
    """minari: the datasets root (default runs/minari; MINARI_DATASETS_PATH loads from it); lerobot: the dataset's root (default runs/lerobot/<task>)"""
    dataset_id: str | None = None
    """the dataset's id (default: minari hgar/<task>/expert-v0, lerobot hgar/<task>)"""
    obs_type: str = "state"
    """minari: the env observation the episodes are replayed with, as gym.make(..., obs_type=...) takes it"""
    video: bool = False
    """lerobot: the frames as AV1 videos, as LeRobot's own datasets are (lossy; off: lossless PNG frames)"""
    images: bool = True
    """lerobot: the camera frames (off: a low-dim dataset, as LeRobot's pusht_keypoints)"""
    env_state: bool = False
    """lerobot: the object state as observation.environment_state too, an input of LeRobot policies (off: only in hgar.state)"""
    overwrite: bool = False
    """replace a dataset of this id already in --out"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        if self.out is None:
            name = Path(self.data).name.removesuffix(".zarr")
            self.out = "runs/minari" if self.format == "minari" else f"runs/lerobot/{name}"


def replay(env: gym.Env, seed: int, actions: np.ndarray, success: bool) -> dict:
    """One recorded episode played again: T + 1 observations, and T rewards, terminations, truncations."""
    obs, info = env.reset(seed=seed)
    observations, rewards, terminations, truncations = [obs], [], [], []
    ended = False
    for t, action in enumerate(actions):
        if ended:
            raise UserError(f"the replay of seed {seed} ended at step {t} of the {len(actions)} recorded")
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
        ended = terminated or truncated
    if bool(info.get("is_success")) != success:
        raise UserError(f"the replay of seed {seed} ended {'without' if success else 'with'} the recorded success")
    if not ended:  # the recording ended here (collection stops at the end): the time limit, as a truncation
        truncations[-1] = True
    stack = (lambda xs: {k: np.stack([x[k] for x in xs]) for k in xs[0]}) if isinstance(obs, dict) else np.stack
    return {"seed": seed, "observations": stack(observations), "actions": np.asarray(actions),
            "rewards": np.asarray(rewards), "terminations": np.asarray(terminations),
            "truncations": np.asarray(truncations)}


def export_minari(args: ExportArgs) -> str:
    """The dataset as a Minari dataset under ``args.out``; returns its id."""
    try:
        import minari  # noqa: F401 (here, so that a missing install is said before any work)
    except ImportError as err:
        raise UserError(f"--format minari needs Minari: pip install -e \".[minari]\" ({err})") from None
    from tqdm import tqdm

    from hgar_env.data import dataset

    demos = dataset.load(args.data)
    env_id, task = demos.attrs["env_id"], demos.attrs.get("task", "")
    name = task or env_id.removeprefix("HGAR-").removesuffix("-v0").lower()
    dataset_id = args.dataset_id or f"hgar/{name}/expert-v0"
    kwargs = {"obs_type": args.obs_type, **({"randomize": True} if demos.attrs.get("randomize") else {})}
    env = gym.make(env_id, **kwargs)
    root = Path(args.out)
    final = root / dataset_id  # where Minari keeps a dataset: <root>/<namespace>/<name>-v<N>
    if final.exists() and not args.overwrite:
        raise UserError(f"{final} already holds the Minari dataset {dataset_id}; pass --overwrite to replace it")
    episodes = []
    for i in tqdm(range(demos.n_episodes), desc=f"replay {env_id}", disable=not args.progress, file=sys.stderr):
        ep = demos.episode(i)
        episodes.append(replay(env, int(demos.meta["episode_seeds"][i]), ep["action"],
                               bool(demos.meta["episode_success"][i])))
    root.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=".export.tmp-", dir=root))
    previous = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(tmp_root)
        with warnings.catch_warnings():  # Minari warns of each metadata field left None (here: an email)
            warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
            _create(dataset_id, episodes, env, demos, args)  # into <tmp_root>/<dataset_id>
        if final.exists():  # --overwrite
            shutil.rmtree(final)
        for meta in tmp_root.rglob("namespace_metadata.json"):  # the namespaces' own files, where missing
            dest = root / meta.relative_to(tmp_root)
            if not dest.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(meta, dest)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp_root / dataset_id, final)
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
        shutil.rmtree(tmp_root, ignore_errors=True)
    return dataset_id


def _create(dataset_id: str, episodes: list[dict], env: gym.Env, demos, args: ExportArgs):
    from importlib.metadata import version

    import minari
    from minari.data_collector import EpisodeBuffer

    minari.create_dataset_from_buffers(
        # the spec without our vector entry point (a partial, which gymnasium's JSON cannot hold; a
        # recovered env is one env), with the kwargs the episodes were replayed with
        dataset_id, [EpisodeBuffer(id=k, **e) for k, e in enumerate(episodes)],
        env=dataclasses.replace(env.spec, vector_entry_point=None), data_format="hdf5",
        algorithm_name=f"hgar scripted expert ({demos.attrs.get('expert', env.spec.id)})",
        author="hgar", code_permalink=f"hgar {version('hgar')}",
        description=f"{demos.n_episodes} scripted-expert episodes of {env.spec.id} (obs_type {args.obs_type!r}), "
                    f"replayed from {args.data} (seeds {int(demos.meta['episode_seeds'].min())} to "
                    f"{int(demos.meta['episode_seeds'].max())})")


def cli(args: ExportArgs) -> int:
    if args.format == "lerobot":
        from hgar_env.data.lerobot_format import export_lerobot

        repo_id = export_lerobot(args)
        print(f"hgar export: wrote the LeRobotDataset {repo_id} into {args.out}")
        print(f"next: python -c \"from lerobot.datasets.lerobot_dataset import LeRobotDataset as D; "
              f"print(D('{repo_id}', root='{args.out}'))\"; lerobot-train --dataset.repo_id={repo_id} "
              f"--dataset.root={args.out} ...; hgar import --data {args.out} --out <a .zarr>")
        return 0
    dataset_id = export_minari(args)
    print(f"hgar export: wrote the Minari dataset {dataset_id} into {args.out}")
    print(f"next: MINARI_DATASETS_PATH={args.out} python -c \"import minari; d = minari.load_dataset('{dataset_id}'); "
          "env = d.recover_environment()\"")
    return 0
