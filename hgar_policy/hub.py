"""Checkpoints by name: Hugging Face Hub repo ids, ``push_to_hub``, and the model card in every checkpoint.

    HGARPolicy.from_pretrained("user/hgar-pusht")           # the Hub, or its local cache when offline
    HGARPolicy.from_pretrained("user/hgar-pusht@v1")        # a branch, tag or commit
    policy.push_to_hub("user/hgar-pusht")                   # save_pretrained, then one upload

Through ``huggingface_hub`` (``pip install -e ".[hub]"``). A repo id is resolved from the local cache
first (``HF_HUB_CACHE``), so a checkpoint downloaded once loads with ``HF_HUB_OFFLINE=1`` or no network
at all; only a repo missing from the cache is fetched.

The model card (``README.md``, the Hub's format: YAML front matter, then Markdown) is written with each
checkpoint: the task, the observation mode and preset, the data and the budget it was trained on, the
figures its trainer measured, and each ``hgar eval`` run of it (``record_evaluation``: one row per task and
seed range, the latest replacing an earlier one of the same seeds).
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

from hgar_env.errors import MissingInputError, UserError

CARD, EVALS = "README.md", "evaluations.json"
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+(@[\w./-]+)?$")


def _hub():
    try:
        import huggingface_hub
    except ImportError as err:
        raise UserError(f"a Hub repo id needs huggingface_hub: pip install -e \".[hub]\" ({err})") from None
    return huggingface_hub


def is_repo_id(name: str | os.PathLike) -> bool:
    """``user/name`` or ``user/name@revision`` that is not a path on this machine."""
    return not Path(name).exists() and bool(_REPO_ID.match(str(name))) and not str(name).startswith((".", "/"))


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A checkpoint directory, or a Hub repo id's snapshot directory (the local cache first)."""
    if not is_repo_id(name_or_path):
        return Path(name_or_path)
    try:
        hub = _hub()
    except ValueError:  # most likely a mistyped path: say both
        raise MissingInputError(f"{name_or_path}: no such checkpoint directory (and, without huggingface_hub, not "
                                "looked up as a Hub repo id: pip install -e \".[hub]\")") from None
    repo_id, _, revision = str(name_or_path).partition("@")
    try:
        return Path(hub.snapshot_download(repo_id, revision=revision or None, local_files_only=True))
    except Exception:  # not in the cache, or only part of it (huggingface_hub's errors differ by version)
        pass
    try:
        return Path(hub.snapshot_download(repo_id, revision=revision or None))
    except Exception as err:  # offline, unknown repo, no network: one line, what was tried
        raise MissingInputError(f"{name_or_path}: no such checkpoint directory, and the Hub repo is neither in the "
                                f"local cache ({_cache_dir()}) nor reachable "
                                f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None


def _cache_dir() -> str:
    from huggingface_hub import constants

    return constants.HF_HUB_CACHE


def push_to_hub(policy, repo_id: str, private: bool = False, token: str | None = None,
                commit_message: str = "hgar checkpoint") -> str:
    """Save ``policy`` and upload the checkpoint (model card included) as one commit; returns its URL."""
    hub = _hub()
    api = hub.HfApi(token=token)
    with tempfile.TemporaryDirectory() as tmp:
        folder = policy.save_pretrained(Path(tmp) / "checkpoint")
        api.create_repo(repo_id, private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message=commit_message)
    return str(getattr(info, "commit_url", info))


# -- the model card -----------------------------------------------------------------------------------
def model_card(cfg, card: dict | None = None, evaluations: list[dict] | None = None) -> str:
    """README.md for a checkpoint of ``cfg``: what it is, what made it, what it scored."""
    extra, card = cfg.extra, dict(card or {})
    task = next((name for name, i in _tasks().items() if i == cfg.env_id), cfg.env_id)
    tags = ["robotics", "imitation-learning", "hgar", task] + (["reinforcement-learning"] if "finetune" in extra else [])
    lines = ["---", "library_name: hgar", "tags:", *[f"- {t}" for t in tags], "---", "",
             f"# H-GAR policy for {cfg.env_id}", "",
             f"An H-GAR policy ({extra.get('preset') or 'custom'} preset, ablation {extra.get('ablation') or 'full'}, "
             f"{cfg.obs_mode} observations) for the `{cfg.env_id}` task of "
             "[hgar](https://arxiv.org/abs/2511.17079) (H-GAR: goal observation, coarse action chunk, "
             "goal-conditioned refinement).", "", "## Training", ""]
    if extra.get("demo_seeds"):
        lo, hi = extra["demo_seeds"]
        card.setdefault("demonstration seeds", f"{lo} to {hi}")
    if "finetune" in extra:
        ft = extra["finetune"]
        n = ft.get("iterations")
        card.setdefault("RL fine-tuning", f"DPPO, {n} iteration{'' if n == 1 else 's'}, {ft.get('env_steps')} env steps, "
                                          f"{ft.get('reward')} reward, the last {ft.get('ft_steps')} denoising steps")
    lines += [f"- {k}: {v}" for k, v in card.items()] or ["- (no record of the run)"]
    lines += ["", "## Evaluations", ""]
    if evaluations:
        lines += ["| task | seeds | episodes | success (95 % CI) | score | command |", "|---|---|---|---|---|---|"]
        for e in evaluations:
            lo, hi = e["success_ci95"]
            score = "" if e.get("score") is None else f"{e['score']:.3f}"
            lines.append(f"| {e['env_id']} | {e['seed_start']}.. | {e['episodes']} | {100 * e['success_rate']:.0f} % "
                         f"({100 * lo:.0f}-{100 * hi:.0f}) | {score} | `{e.get('command') or ''}` |")
    else:
        lines.append("None recorded yet: `hgar eval --policy <this directory>` adds one.")
    lines += ["", "## Use", "", "```python", "from hgar_policy import HGARPolicy", "",
              "policy = HGARPolicy.from_pretrained(\"<this directory or a Hub repo id>\")",
              "action = policy.select_action(obs)  # one env's observation, or a batch", "```", ""]
    return "\n".join(lines)


def _tasks() -> dict:
    import hgar_env

    return hgar_env.TASKS


def write_card(directory: Path, cfg, card: dict | None) -> None:
    """The model card of a checkpoint being written (``directory`` is still its temporary directory)."""
    (Path(directory) / CARD).write_text(model_card(cfg, card))
    if card:
        (Path(directory) / "card.json").write_text(json.dumps(card, indent=1))


def _bank_kept(cfg, results: dict) -> str | None:
    """The memory bank an evaluation kept instead of the trained one ("fifo, 16"), or None (as trained)."""
    bank = results.get("policy", {}).get("bank")
    return None if bank == cfg.bank else bank


def record_evaluation(directory: str | os.PathLike, cfg, results: dict) -> None:
    """Add an ``hgar eval`` run to the checkpoint's card (atomically: a temporary file renamed over it)."""
    directory = Path(directory)
    if not os.access(directory, os.W_OK):  # a read-only checkpoint (a Hub snapshot): its card stays as it is
        return
    m = results["metrics"]
    row = {"env_id": results["env_id"], "seed_start": results["seeds"]["start"], "episodes": m["episodes"],
           "success_rate": m["success_rate"], "success_ci95": m["success_ci95"], "score": m.get("score"),
           "command": results.get("command"), "bank": _bank_kept(cfg, results)}
    path = directory / EVALS
    rows = json.loads(path.read_text()) if path.exists() else []
    key = ("env_id", "seed_start", "episodes", "bank")  # one row per evaluation setting (a bank kept at inference too)
    rows = [r for r in rows if tuple(r.get(k) for k in key) != tuple(row[k] for k in key)] + [row]
    card = json.loads((directory / "card.json").read_text()) if (directory / "card.json").exists() else None
    for name, text in ((EVALS, json.dumps(rows, indent=1)), (CARD, model_card(cfg, card, rows))):
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=directory)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, directory / name)
