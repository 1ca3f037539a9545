"""What every fine-tuning method's run shares: its files, its env slots' episode seeds, its in-run
evaluations and ``best/``, and the log columns every method writes (``finetune.train``'s loop drives a
``Run``; DPPO's is ``finetune.train._Run``, qc's ``finetune.qc_run.QCRun``)."""

from __future__ import annotations

import json

import numpy as np

from hgar_env.errors import UserError
from hgar_env.seeds import FINETUNE
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.policy import HGARPolicy
from hgar_policy.runs import replace_dir

STATE = "finetune_state.pt"
BEST = "selection.json"  # in best/: the iteration it holds and what chose it
LOG_COLUMNS = ["iteration", "time/elapsed_s", "train/env_steps", "train/chunks", "train/episodes",
               "train/success_rate", "train/return", "train/reward_per_chunk", "train/kl", "train/clip_fraction",
               "train/value_mse", "train/value_ev", "eval/success_rate", "eval/score",
               # where each iteration's wall time goes: collecting its chunks, the PPO update, the evaluation
               "time/collect_s", "time/update_s", "time/eval_s"]

# the episode seeds of fine-tuning's env slots (hgar_env.seeds): far from evaluation's and the demonstrations'
SEED_BASE = FINETUNE


class Run:
    """What every fine-tuning method's run keeps: its settings, directories, policy, counters and env
    slots' episode seeds, its in-run evaluations and ``best/``. A method's run adds its learner and
    ``finetuned_policy``, ``checkpoint`` and ``load``."""

    def __init__(self, args, out, source, policy, env_id, device, stage_names=()):
        self.args, self.out, self.source, self.policy, self.env_id, self.device = args, out, source, policy, env_id, device
        self.stage_names = tuple(stage_names)  # an ALOHA task's stages: each gets its columns in the log
        self.iteration, self.frames = 0, 0
        slots = args.num_collectors * args.num_envs
        # each env slot's next episode seed (the one it is playing, if unfinished): a resumed run starts there
        self.seeds = SEED_BASE * (args.seed + 1) + np.arange(slots)

    def note_seeds(self, batch) -> None:
        """After collecting ``batch`` (slots, T): each slot's episode at its end, or the next if it ended."""
        seed = batch["next", "episode_seed"].reshape(len(self.seeds), -1)[:, -1].cpu().numpy().astype(np.int64)
        ended = batch["next", "done"].reshape(len(self.seeds), -1)[:, -1].cpu().numpy().astype(np.int64)
        self.seeds = seed + ended * len(self.seeds)

    def finetuned_policy(self) -> HGARPolicy:
        raise NotImplementedError

    def keep_if_best(self, metrics: dict) -> None:
        """After an in-run evaluation: save the policy as ``best/`` when it beats every earlier one of this
        run (the pretrained policy's, at iteration 0, included) on ``selection_key``. The evaluations' seeds
        (from 100,000) are the ones the checkpoint is chosen on: report on others."""
        key, kept = selection_key(metrics), self.best()
        if kept is not None and key <= tuple(kept["key"]):
            return
        tmp = self.out / "best.tmp-finetune"
        self.finetuned_policy().save_pretrained(tmp, {"pretrained checkpoint": str(self.source),
                                                      "command": "hgar finetune: its in-run evaluations' best"})
        (tmp / BEST).write_text(json.dumps({"iteration": self.iteration, "env_steps": self.frames, "key": list(key),
                                            "success_rate": metrics["success_rate"],
                                            "episodes": self.args.eval_episodes}, indent=1))
        replace_dir(tmp, self.out / "best")

    def best(self) -> dict | None:
        """What ``best/`` holds (its iteration, env steps, selection key), or None before any evaluation."""
        path = self.out / "best" / BEST
        return json.loads(path.read_text()) if path.exists() else None

    def resume_seeds(self, state: dict) -> None:
        """The episode seeds each env slot of the resumed run stopped at (before its collector is made)."""
        seeds = state["episode_seeds"].numpy().astype(np.int64)
        if len(seeds) != len(self.seeds):
            raise UserError(f"the run collected on {len(seeds)} envs; --num-envs x --num-collectors must stay "
                            f"{len(seeds)} to resume it")
        self.seeds = seeds

    def evaluate(self) -> dict:
        args = self.args
        res = evaluate(self.finetuned_policy(), self.env_id, args.eval_episodes, num_envs=args.eval_envs, videos=0,
                       progress=False, device=self.device, out=self.out / "evals" / f"iter_{self.iteration:04d}",
                       max_episode_steps=args.max_episode_steps)
        return res["metrics"]


def selection_key(metrics: dict) -> tuple[float, float]:
    """What ``best/`` is chosen by: the success rate, then PushT's mean score or an ALOHA task's mean
    stage completion (the partial progress), larger is better."""
    rates = metrics.get("stage_rates") or {}
    second = metrics.get("score")
    if second is None:
        second = float(np.mean(list(rates.values()))) if rates else 0.0
    return float(metrics["success_rate"]), float(second)
