"""The README's python blocks run as written, in order, in one interpreter, after the smoke quickstart
the README names beside its set-up command."""

import re
from pathlib import Path

from hgar_app.cli import main as hgar

README = Path(__file__).parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_the_api_sb3_torchrl_and_evaluation_blocks():
    text = "\n".join(python_blocks())
    for needed in ("HGARPolicy.from_pretrained", "evaluate_policy", "InitTracker", "as_tensordict_module",
                   "from hgar_policy.evaluation.evaluate import evaluate"):
        assert needed in text, needed


def test_every_python_block_runs_after_the_smoke_quickstart(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the README's paths are relative to where the quickstart ran
    assert hgar(["quickstart", "--budget", "smoke"]) == 0
    namespace: dict = {"__name__": "__readme__"}
    for k, block in enumerate(python_blocks()):
        exec(compile(block, f"README.md python block {k + 1}", "exec"), namespace)
    # what the blocks left behind is what they promise
    assert namespace["policy"].cfg.env_id == "HGAR-PushT-v0"
    assert namespace["rollout"]["action"].shape[-1] == 2
    assert 0.0 <= namespace["results"]["metrics"]["success_rate"] <= 1.0
