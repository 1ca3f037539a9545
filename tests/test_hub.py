"""Checkpoints by name (``hgar_policy.hub``): the model card in every checkpoint and the evaluations it
lists, a Hub repo id resolved from the local cache with no network, and ``push_to_hub``'s one upload."""

import shutil

import pytest
import torch

from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.policy import HGARPolicy
from test_finetune import tiny_policy


def test_every_checkpoint_has_a_model_card_and_lists_its_evaluations(tmp_path):
    ckpt = tiny_policy().save_pretrained(tmp_path / "ckpt", {"data": "runs/demos/pusht.zarr (9 episodes)"})
    card = (ckpt / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: hgar\ntags:\n- robotics\n") and "- pusht\n" in card
    assert "# H-GAR policy for HGAR-PushT-v0" in card and "- data: runs/demos/pusht.zarr (9 episodes)" in card
    assert "None recorded yet" in card
    first = evaluate(str(ckpt), "pusht", episodes=2, videos=0, progress=False, max_episode_steps=8,
                     out=tmp_path / "ev", command="hgar eval --policy ckpt --episodes 2")
    evaluate(str(ckpt), "pusht", episodes=2, videos=0, progress=False, max_episode_steps=8, out=tmp_path / "ev2")
    evaluate(str(ckpt), "pusht", episodes=1, seed_start=7, videos=0, progress=False, max_episode_steps=8,
             out=tmp_path / "ev3")
    card = (ckpt / "README.md").read_text()
    rows = [line for line in card.splitlines() if line.startswith("| HGAR-PushT-v0")]
    assert len(rows) == 2  # the same seeds again replace their row; other seeds add one
    m = first["metrics"]
    assert rows[0].startswith(f"| HGAR-PushT-v0 | 100000.. | 2 | {100 * m['success_rate']:.0f} % ")
    assert rows[1].startswith("| HGAR-PushT-v0 | 7.. | 1 |") and "- data: runs/demos/pusht.zarr" in card
    assert HGARPolicy.from_pretrained(ckpt).cfg.env_id == "HGAR-PushT-v0"  # the card is not in the way


def test_a_mistyped_path_is_named_as_such_without_huggingface_hub(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # the default install: no hub extra
    with pytest.raises(FileNotFoundError, match=r"runs/nothere: no such checkpoint directory \(and, without "
                                                r"huggingface_hub, not looked up as a Hub repo id"):
        HGARPolicy.from_pretrained("runs/nothere")


hub = pytest.importorskip("huggingface_hub", reason="the hub extra: pip install -e \".[hub]\"")
from huggingface_hub import constants  # noqa: E402


def _cache(tmp_path, monkeypatch, repo="someone/hgar-tiny", commit="0123456789abcdef0123456789abcdef01234567"):
    """A Hub cache holding ``repo`` at ``commit`` (main), laid out as huggingface_hub writes it."""
    cache = tmp_path / "hub"
    folder = cache / f"models--{repo.replace('/', '--')}"
    tiny_policy().save_pretrained(tmp_path / "src")
    shutil.copytree(tmp_path / "src", folder / "snapshots" / commit)
    (folder / "refs").mkdir(parents=True)
    (folder / "refs" / "main").write_text(commit)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)  # nothing here reaches the Hub
    return repo, commit


def test_a_hub_repo_id_loads_from_the_local_cache_offline(tmp_path, monkeypatch):
    repo, commit = _cache(tmp_path, monkeypatch)
    want = tiny_policy().state_dict()
    for name in (repo, f"{repo}@main", f"{repo}@{commit}"):
        loaded = HGARPolicy.from_pretrained(name)
        assert all(torch.equal(v, want[k]) for k, v in loaded.state_dict().items())
    result = evaluate(repo, "pusht", episodes=1, videos=0, progress=False, max_episode_steps=8)
    assert result["metrics"]["episodes"] == 1
    with pytest.raises(FileNotFoundError, match="someone/absent: no such checkpoint directory, and the Hub repo is "
                                                "neither in the local cache"):
        HGARPolicy.from_pretrained("someone/absent")
    with pytest.raises(FileNotFoundError, match="not an H-GAR checkpoint"):  # a path is never taken for a repo id
        HGARPolicy.from_pretrained(tmp_path)


def test_push_to_hub_uploads_the_saved_checkpoint_with_its_card_in_one_commit(tmp_path, monkeypatch):
    calls = []

    def create_repo(self, repo_id, private=False, exist_ok=False):
        calls.append(("create", repo_id, private, exist_ok))

    def upload_folder(self, repo_id, folder_path, commit_message):  # the network boundary: what would be sent
        from pathlib import Path

        calls.append(("upload", repo_id, sorted(p.name for p in Path(folder_path).iterdir()), commit_message))
        return hub.CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/1", commit_message=commit_message,
                              commit_description="", oid="1" * 40)

    monkeypatch.setattr(hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(hub.HfApi, "upload_folder", upload_folder)
    url = tiny_policy().push_to_hub("someone/hgar-tiny", private=True)
    assert url == "https://huggingface.co/someone/hgar-tiny/commit/1"
    assert calls == [("create", "someone/hgar-tiny", True, True),
                     ("upload", "someone/hgar-tiny", ["README.md", "config.json", "model.safetensors",
                                                      "normalizer.safetensors"], "hgar checkpoint")]
