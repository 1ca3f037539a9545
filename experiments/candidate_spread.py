"""How different the refiner's N candidate chunks are at a state, from a best-of-N ``qc`` run's replay.

    python experiments/candidate_spread.py runs/finetune/mouse-qs-qc-bo4-shaped-12

Best-of-N (``hgar finetune --algo qc --samples N --residual-scale 0``) executes the chunk its critic rates
highest among N that the frozen refiner samples from one observation; it can only improve on the base
where those N differ in what they do. Each online row of the run's replay (``replay/iter_NNNN.pt``)
holds the N candidates sampled at its next state (``next_candidates``, the executed steps, normalised
to [-1, 1] per action dimension) and the chunk it executed. The printed figures, per action dimension:
the candidates' spread at a state (the largest minus the smallest, at each step, averaged over the
chunk's steps and the rows), the executed chunk's own motion (its last step minus its first) and the
executed chunks' spread across states (their mean's standard deviation). A diagnostic of past runs, not
a use of the library; it made docs/finetuning.md's paragraph on what limits best-of-N on the mouse.
"""

import argparse
from pathlib import Path

import numpy as np
import torch


def load_rows(run: Path) -> dict[str, np.ndarray]:
    """The online replay's ``next_candidates`` (R, N, Ta x Da) and ``chunk`` (R, Ta x Da), every iteration's."""
    files = sorted((run / "replay").glob("iter_*.pt"))
    if not files:
        raise SystemExit(f"{run}/replay holds no iteration's rows (iter_NNNN.pt): is it a qc run?")
    parts = [torch.load(f, weights_only=False) for f in files]
    return {k: torch.cat([p[k] for p in parts]).float().numpy() for k in ("next_candidates", "chunk")}


def spread(rows: dict[str, np.ndarray], action_dim: int) -> dict[str, np.ndarray]:
    """Per action dimension (Da,): ``within_state``, ``chunk_motion`` and ``across_states`` (the module
    docstring)."""
    cands = rows["next_candidates"]
    R, N, _ = cands.shape
    cands = cands.reshape(R, N, -1, action_dim)  # (R, N, Ta, Da)
    chunks = rows["chunk"].reshape(R, -1, action_dim)
    return {"within_state": (cands.max(1) - cands.min(1)).mean(axis=(0, 1)),
            "chunk_motion": np.abs(chunks[:, -1] - chunks[:, 0]).mean(0),
            "across_states": chunks.mean(1).std(0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="a qc fine-tuning run directory (runs/finetune/NAME) with best-of-N")
    parser.add_argument("--action-dim", type=int, default=7, help="the action's size (ALOHA: 7; PushT: 2)")
    args = parser.parse_args()
    rows = load_rows(Path(args.run))
    if rows["next_candidates"].shape[1] < 2:
        raise SystemExit(f"{args.run} sampled one candidate per state: it is not a best-of-N run")
    s = spread(rows, args.action_dim)
    print(f"{len(rows['chunk'])} online rows, {rows['next_candidates'].shape[1]} candidates each (normalised units)")
    print("| dimension | " + " | ".join(str(i) for i in range(args.action_dim)) + " |")
    print("|---" * (args.action_dim + 1) + "|")
    for key in ("within_state", "chunk_motion", "across_states"):
        print(f"| {key} | " + " | ".join(f"{v:.4f}" for v in s[key]) + " |")


if __name__ == "__main__":
    main()
