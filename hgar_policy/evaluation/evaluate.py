"""Scripted closed-loop evaluation: ``hgar eval`` and ``evaluate()``.

    hgar eval --policy runs/pretrain/pusht_lowdim_tiny/checkpoint --num-envs 2
    hgar eval --policy expert --task pusht-m --seed-start 0 --episodes 100

Episodes run in a Gymnasium vector env (sync or async) with autoreset off. The harness starts each
episode itself with the next seed of a fixed range (default 50 seeds from 100000, disjoint from the
demonstrations' 0, 1, ...), and every agent draws its randomness from a stream seeded by the episode's
seed, so an episode depends on its seed alone: the metrics are identical with 1 or N envs, sync or
async. An env whose seeds are used up is reset with its last seed and idles; its steps are not counted.

Policies: an H-GAR checkpoint directory, ``expert`` (the task's scripted expert), ``random`` (uniform
actions), ``lerobot:<dir>`` (a LeRobot policy, run by LeRobot's code: ``hgar_policy.evaluation.lerobot_agent``), or
any object with ``select_action(obs, episode_start)`` or SB3's ``predict(obs, state, episode_start,
deterministic)`` (through the Python function); the adapters are in ``hgar_policy.evaluation.agents``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_env.errors import MissingInputError, UserError
from hgar_env.seeds import EVAL
from hgar_policy.evaluation.agents import Agent, action_space, make_agent
from hgar_policy.policy import HGARPolicy

VECTORIZATIONS = ("sync", "async", "process")

SEED_START, EPISODES = EVAL, 50


# -- episodes ------------------------------------------------------------------------------------------
@dataclass
class Episode:
    seed: int
    length: int = 0
    ret: float = 0.0
    success: bool = False  # info["is_success"] at any step
    score: float | None = None  # max of info["reward_coverage"] (the PushT score), where the env gives it
    terminated: bool = False
    truncated: bool = False
    stages: dict = field(default_factory=dict)  # stage -> completed at any step
    first_success: int | None = None
    stage_steps: dict = field(default_factory=dict)  # stage -> the step it was first completed at

    def add(self, reward: float, info: dict, terminated: bool, truncated: bool) -> None:
        self.length += 1
        self.ret += float(reward)
        if info.get("is_success") and not self.success:
            self.success, self.first_success = True, self.length
        if "reward_coverage" in info:
            self.score = max(self.score or 0.0, float(info["reward_coverage"]))
        for name, done in (info.get("stages") or {}).items():
            self.stages[name] = bool(self.stages.get(name, False) or done)
            if done and name not in self.stage_steps:
                self.stage_steps[name] = self.length
        self.terminated, self.truncated = bool(terminated), bool(truncated)


def _rows(info: dict, n: int) -> list[dict]:
    """A vector env's info (arrays with ``_key`` masks, nested for dicts) -> one dict per env."""
    rows = [{} for _ in range(n)]
    for key, value in info.items():
        if key.startswith("_"):
            continue
        mask = info.get(f"_{key}", np.ones(n, dtype=bool))
        parts = _rows(value, n) if isinstance(value, dict) else None
        for i in range(n):
            if mask[i]:
                rows[i][key] = parts[i] if parts is not None else value[i]
    return rows


def run_episodes(agent: Agent, env_id: str, seeds: list[int], num_envs: int = 1, vectorization: str = "sync",
                 video_episodes: int = 0, env_kwargs: dict | None = None, max_episode_steps: int | None = None,
                 progress: bool = True):
    """Play one episode per seed. Returns (episodes sorted by seed, {seed: recorded frames} for the first
    ``video_episodes`` seeds). A recorded episode keeps its rendered frames, its observations and, when
    the agent predicts them, (step, predicted future observations) pairs."""
    from tqdm import tqdm

    if vectorization not in VECTORIZATIONS:
        raise UserError(f"vectorization must be one of {', '.join(VECTORIZATIONS)}, got {vectorization!r}")
    num_envs = max(1, min(num_envs, len(seeds)))
    record = set(seeds[:video_episodes])
    kwargs = {"obs_type": agent.obs_type, **agent.env_kwargs, **(env_kwargs or {})}
    if record:
        kwargs["render_mode"] = "rgb_array"
    spec = gym.spec(env_id)
    if max_episode_steps is not None:
        spec = dataclasses.replace(spec, max_episode_steps=max_episode_steps)
    if vectorization == "process":  # the id's own vector env: worker processes over shared memory
        # The policy runs between steps, so idle workers sleep at once instead of polling (spin_s=0).
        envs = gym.make_vec(spec, num_envs=num_envs, vectorization_mode="vector_entry_point",
                            autoreset_mode=gym.vector.AutoresetMode.DISABLED, spin_s=0.0, **kwargs)
    else:
        envs = gym.make_vec(spec, num_envs=num_envs, vectorization_mode=vectorization,
                            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED}, **kwargs)
    todo = list(seeds)
    slot = [todo.pop(0) for _ in range(num_envs)]
    active = np.ones(num_envs, dtype=bool)
    episodes, recordings = {}, {}
    bar = tqdm(total=len(seeds), desc=f"eval {env_id}", unit="ep", disable=not progress, leave=False)
    try:
        obs, info = envs.reset(seed=slot)
        infos = _rows(info, num_envs)
        for i, s in enumerate(slot):
            episodes[s] = Episode(s)
            agent.start(i, s)
        _record(recordings, record, slot, active, envs, obs, infos, agent, first=True)
        while active.any():
            actions = agent.act(obs, infos, active.copy())
            obs, rewards, terms, truncs, info = envs.step(actions)
            infos = _rows(info, num_envs)
            done = terms | truncs  # an idle env (seeds used up) may end again: it is reset, not counted
            ended = done & active
            for i in np.flatnonzero(active):
                episodes[slot[i]].add(rewards[i], infos[i], terms[i], truncs[i])
            _record(recordings, record, slot, active & ~ended, envs, obs, infos, agent)
            if done.any():
                for i in np.flatnonzero(ended):
                    bar.update(1)
                    if todo:
                        slot[i] = todo.pop(0)
                        episodes[slot[i]] = Episode(slot[i])
                        agent.start(i, slot[i])
                    else:
                        active[i] = False  # reset with its last seed, then idle
                obs, info = envs.reset(seed=list(slot), options={"reset_mask": done})
                for i, row in enumerate(_rows(info, num_envs)):
                    if done[i]:
                        infos[i] = row
                _record(recordings, record, slot, ended & active, envs, obs, infos, agent, first=True)
    finally:
        bar.close()
        envs.close()
    return [episodes[s] for s in sorted(episodes)], recordings


def _record(recordings, record, slot, rows, envs, obs, infos, agent, first=False) -> None:
    """Store what the report shows for the recorded episodes (rendered frame, observation, prediction)."""
    want = [i for i in np.flatnonzero(rows) if slot[i] in record]
    if not want:
        return
    renders = envs.call("render")
    for i in want:
        rec = recordings.setdefault(slot[i], {"frames": [], "obs": [], "infos": [], "predictions": []})
        rec["frames"].append(renders[i])
        rec["obs"].append(_obs_row(obs, i))
        rec["infos"].append({k: infos[i].get(k) for k in ("coverage", "is_success", "stage", "stages")})
        pred = None if first else agent.predicted(i)  # at a reset it would be the last episode's
        if pred is not None and (not rec["predictions"] or rec["predictions"][-1][1] is not pred):
            rec["predictions"].append((len(rec["obs"]) - 2, pred))  # made at the previous observation


def _obs_row(obs, i):
    if isinstance(obs, dict):
        return {k: np.array(v[i]) for k, v in obs.items()}
    return np.array(obs[i])


# -- metrics -------------------------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k / n (95 % for z = 1.96)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))  # exact at 0 and 1, not 1 - 1e-16


def metrics(episodes: list[Episode]) -> dict:
    n = len(episodes)
    k = sum(e.success for e in episodes)
    out = {
        "episodes": n,
        "success_rate": k / n,
        "success_ci95": list(wilson(k, n)),
        "mean_return": float(np.mean([e.ret for e in episodes])),
        "mean_length": float(np.mean([e.length for e in episodes])),
        "median_length": float(np.median([e.length for e in episodes])),
        "terminated": sum(e.terminated for e in episodes),
        "truncated": sum(e.truncated for e in episodes),
    }
    if all(e.score is not None for e in episodes):
        out["score"] = float(np.mean([e.score for e in episodes]))
    names = list(dict.fromkeys(name for e in episodes for name in e.stages))
    if names:  # stage-wise completion, as the paper's Table 2 gives it for the ALOHA tasks
        done = {name: sum(bool(e.stages.get(name, False)) for e in episodes) for name in names}
        out["stage_rates"] = {name: k / n for name, k in done.items()}
        out["stage_ci95"] = {name: list(wilson(k, n)) for name, k in done.items()}
        # when each stage was first done, in the episodes that did it: a stage done late points at time,
        # one never done at skill
        out["stage_median_step"] = {}
        for name in names:
            steps = [e.stage_steps[name] for e in episodes if name in e.stage_steps]
            out["stage_median_step"][name] = float(np.median(steps)) if steps else None
    return out


# -- the whole evaluation ------------------------------------------------------------------------------
def evaluate(policy, task: str | None = None, episodes: int = EPISODES, seed_start: int = SEED_START,
             num_envs: int = 1, vectorization: str = "sync", obs_type: str | None = None, out: str | Path | None = None,
             videos: int = 3, batched: bool = False, progress: bool = True, device: str = "cpu",
             max_episode_steps: int | None = None, fvd_i3d: str | Path | None = None, command: str | None = None,
             env_kwargs: dict | None = None, bank_strategy: str | None = None, bank_size: int | None = None,
             samples: int | None = None, pessimism: float | None = None) -> dict:
    """Evaluate ``policy`` on seeds ``seed_start, ..., seed_start + episodes - 1``; with ``out``, write the
    run directory (results.json, episodes.csv, summary.md, videos, the prediction picture). Returns the
    results dict. ``batched`` predicts all envs' chunks in one batch: faster, but the actions then depend
    on the batch size in the last bits, so results are no longer identical across ``num_envs``.
    ``bank_strategy`` / ``bank_size``: an H-GAR policy keeps this memory bank instead of its trained one
    (``HGARPolicy.keep_bank``); ``samples``: a best-of-N checkpoint picks among this many chunks
    (``HGARPolicy.keep_samples``)."""
    from hgar_policy.evaluation import report
    from hgar_policy.provenance import git_revision, package_versions

    if episodes < 1:
        raise UserError(f"episodes must be at least 1, got {episodes}")
    if num_envs < 1:
        raise UserError(f"num_envs must be at least 1, got {num_envs}")
    policy, path = _load_policy(policy, task, device)
    trained_cfg = getattr(policy, "cfg", None)  # the checkpoint's card describes the policy as trained
    if bank_strategy is not None or bank_size is not None:
        if not isinstance(policy, HGARPolicy):
            raise UserError("--bank-strategy and --bank-size change an H-GAR policy's memory bank; this policy has none")
        policy.keep_bank(bank_strategy, bank_size)
    if samples is not None or pessimism is not None:
        if not isinstance(policy, HGARPolicy):
            raise UserError("--samples and --pessimism set how an H-GAR best-of-N checkpoint picks among chunks; this policy has none")
        policy.keep_samples(policy.cfg.select_samples if samples is None else samples, pessimism)
    env_id = hgar_env.env_id(task) if task else policy.cfg.env_id
    agent, desc = make_agent(policy, env_id, obs_type, batch_invariant=not batched, keep_frames=videos > 0)
    if path is not None:
        desc["path"] = str(path)
    _checkaction_space(policy, env_id)
    seeds = list(range(seed_start, seed_start + episodes))
    _warn_demo_overlap(desc.get("demo_seeds"), seeds)
    start = time.perf_counter()
    pin = not batched and str(device).startswith("cpu")
    with _one_thread(pin) as threads:
        eps, recordings = run_episodes(agent, env_id, seeds, num_envs, vectorization, video_episodes=videos,
                                       env_kwargs=env_kwargs, max_episode_steps=max_episode_steps, progress=progress)
    wall = time.perf_counter() - start
    spec = gym.spec(env_id)
    results = {
        "command": command,
        "env_id": env_id,
        "env_version": spec.version,
        "max_episode_steps": max_episode_steps or spec.max_episode_steps,
        "env_kwargs": {**agent.env_kwargs, **(env_kwargs or {})},  # beside obs_type: what the envs were made with
        "policy": desc,
        "seeds": {"start": seed_start, "count": episodes},
        "num_envs": num_envs,
        "vectorization": vectorization,
        "batched": batched,
        "torch_threads": threads,
        "metrics": metrics(eps),
        "episodes": [vars(e) for e in eps],
        "timing": _timing(agent.chunk_seconds(), wall, eps),
        "git_revision": git_revision(),
        "package_versions": package_versions(),
    }
    if out is not None:
        report.write_run(results, recordings, Path(out), getattr(policy, "cfg", None), fvd_i3d)
        if path is not None:  # the checkpoint's model card lists its evaluations
            from hgar_policy.hub import record_evaluation

            record_evaluation(path, trained_cfg, results)
    return results


def _load_policy(policy, task: str | None, device: str):
    """A checkpoint directory, Hub repo id or ``lerobot:DIR`` loaded; other policies as given. Returns the
    policy and the checkpoint's path (None for anything but an H-GAR checkpoint)."""
    path = None
    if isinstance(policy, (str, Path)) and str(policy).startswith("lerobot:"):
        from hgar_policy.evaluation.lerobot_agent import PREFIX, LeRobotAgent

        if task is None:
            raise UserError("give the task (--task) for a LeRobot policy")
        policy = LeRobotAgent(str(policy)[len(PREFIX):], hgar_env.env_id(task), device)
    elif isinstance(policy, (str, Path)) and str(policy) not in ("expert", "random"):
        from hgar_policy.hub import resolve

        path = resolve(policy)  # a directory, or a Hub repo id's snapshot
        if not path.exists():
            raise MissingInputError(f"no policy at {path}: give an H-GAR checkpoint directory, a Hub repo id, "
                                    "lerobot:DIR, 'expert' or 'random'")
        policy = HGARPolicy.from_pretrained(path, env_id=hgar_env.env_id(task) if task else None, device=device)
    if task is None and not isinstance(policy, HGARPolicy):
        raise UserError("give the task (--task) for a policy that is not an H-GAR checkpoint")
    return policy, path


@contextlib.contextmanager
def _one_thread(pin: bool):
    """Run on one torch intra-op thread when ``pin``, and yield the thread count the episodes ran on.

    torch's CPU kernels split reductions by thread count, and PushT's contacts amplify the last bit: one
    thread makes results independent of the machine's core count (and batch-1 inference of the tiny
    preset is faster on one thread here: 23 against 37 ms per chunk)."""
    import torch

    threads = torch.get_num_threads()
    if pin:
        torch.set_num_threads(1)
    try:
        yield 1 if pin else threads
    finally:
        torch.set_num_threads(threads)


def _checkaction_space(policy, env_id: str) -> None:
    """Refuse a policy whose actions do not fit the env's action space, naming both."""
    space = action_space(env_id)
    if isinstance(policy, HGARPolicy):
        theirs = (policy.cfg.action_dim,)
    elif hasattr(policy, "action_space"):
        theirs = tuple(policy.action_space.shape)
    else:
        return
    if theirs != tuple(space.shape):
        raise UserError(f"the policy's actions have shape {theirs}; {env_id} takes {tuple(space.shape)} ({space})")


def _warn_demo_overlap(demo_seeds, seeds: list[int]) -> None:
    if not demo_seeds:
        return
    lo, hi = demo_seeds
    overlap = [s for s in seeds if lo <= s <= hi]
    if overlap:
        warnings.warn(f"{len(overlap)} evaluation seeds ({overlap[0]}..{overlap[-1]}) lie in the range of the "
                      f"policy's demonstration seeds {lo}..{hi}: those episodes measure recall, not generalisation",
                      stacklevel=3)


def _timing(chunk_seconds: list[float], wall: float, eps: list[Episode]) -> dict:
    out = {"wall_s": wall, "env_steps": sum(e.length for e in eps)}
    out["env_steps_per_s"] = out["env_steps"] / wall
    if chunk_seconds:
        out["latency_ms_per_chunk_median"] = 1000 * float(np.median(chunk_seconds))
        out["chunks"] = len(chunk_seconds)
    return out


@dataclass
class EvalArgs:
    """``hgar eval``'s options."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("policy", "task", "episodes", "seed_start", "num_envs", "out", "videos", "max_steps")

    policy: str
    """an H-GAR checkpoint directory, expert (the task's scripted expert), random, or lerobot:DIR (a LeRobot policy; needs --task)"""
    task: str | None = None
    """task name or env id (default: the checkpoint's; needed for expert and random)"""
    episodes: int = EPISODES
    """episodes, one per seed"""
    seed_start: int = SEED_START
    """the first seed (the demonstrations use 0, 1, ...)"""
    num_envs: int = 2
    """envs run side by side (the metrics are the same for any number)"""
    vectorization: Literal[VECTORIZATIONS] = "sync"
    """sync: one process; async: Gymnasium's AsyncVectorEnv; process: hgar_env's shared-memory worker processes"""
    out: str | None = None
    """run directory (default: runs/eval/<the checkpoint's run, or the policy>-<task or 'own'>)"""
    max_steps: int | None = None
    """episode step limit (default: the env's)"""
    randomize: bool = False
    """the augmented scenes (ALOHA placement and drawer: colours, sizes, toys, layouts)"""
    bank_strategy: Literal["similarity", "fifo", "random"] | None = None
    """the memory bank the H-GAR policy keeps at inference (default: the one it was trained with)"""
    bank_size: int | None = None
    """the memory bank's entries at inference (default: as trained)"""
    samples: int | None = None
    """chunks a best-of-N checkpoint (hgar finetune --algo qc --samples) samples per call for its critic to pick from (default: as fine-tuned)"""
    pessimism: float | None = None
    """a best-of-N checkpoint rates each chunk by its critic's mean less this many of its members' standard deviations (default: as fine-tuned)"""
    videos: int = 3
    """episodes to record as GIFs (the first seeds)"""
    batched: bool = False
    """one batched prediction for all envs: faster, not bit-identical across --num-envs"""
    fvd_i3d: str | None = None
    """a TorchScript I3D feature extractor (a local file) for the FVD of predicted frames"""
    device: str = "auto"
    """torch device of the policy: auto (CUDA when present), cpu, cuda, cuda:N"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        if self.task is not None:
            hgar_env.env_id(self.task)  # UserError naming the valid tasks
        for name, ok, valid in (("episodes", self.episodes >= 1, "at least 1"), ("num_envs", self.num_envs >= 1, "at least 1"),
                                ("videos", self.videos >= 0, "0 or more"),
                                ("max_steps", self.max_steps is None or self.max_steps >= 1, "at least 1"),
                                ("bank_size", self.bank_size is None or self.bank_size >= 2, "at least 2"),
                                ("samples", self.samples is None or self.samples >= 1, "at least 1"),
                                ("pessimism", self.pessimism is None or 0 <= self.pessimism <= 10, "in [0, 10]")):
            if not ok:
                raise UserError(f"--{name.replace('_', '-')} must be {valid}, got {getattr(self, name)}")
        if self.out is None:
            from hgar_policy.runs import run_name

            if self.policy in ("expert", "random"):
                name = self.policy
            elif self.policy.startswith("lerobot:"):
                if self.task is None:
                    raise UserError("give the task (--task) for a LeRobot policy")
                name = "lerobot-" + run_name(self.policy.removeprefix("lerobot:"))
            else:
                name = run_name(self.policy)
            bank = (f"-bank-{self.bank_strategy or 'trained'}-{self.bank_size or 'trained'}"
                    if self.bank_strategy or self.bank_size else "")
            samples = (f"-samples{self.samples}" if self.samples else "") + (f"-lcb{self.pessimism:g}" if self.pessimism else "")
            self.out = str(Path("runs/eval") / f"{name}-{self.task or 'own'}{bank}{samples}")


def cli(args: EvalArgs) -> int:
    """``hgar eval``: evaluate, print the summary, name what was written."""
    from hgar_policy.evaluation.report import summary_line

    device = ("cuda" if _cuda() else "cpu") if args.device == "auto" else args.device
    results = evaluate(args.policy, args.task, args.episodes, args.seed_start, args.num_envs, args.vectorization,
                       out=args.out, videos=args.videos, batched=args.batched, progress=args.progress, device=device,
                       max_episode_steps=args.max_steps, fvd_i3d=args.fvd_i3d, command=" ".join(["hgar", *sys.argv[1:]]),
                       env_kwargs={"randomize": True} if args.randomize else None,
                       bank_strategy=args.bank_strategy, bank_size=args.bank_size, samples=args.samples,
                       pessimism=args.pessimism)
    print(summary_line(results))
    print(f"wrote {args.out}: results.json, summary.md, episodes.csv"
          + (", videos/" if args.videos else ""))
    print(f"next: hgar compare {args.out} <another eval run> puts runs side by side")
    return 0


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()
