"""Two rows of ``hgar study`` pooled over training seeds: is a variant's difference from another the
variant's, or one run's? (issue 52: Table 4's bank row on PushT-M.)

    python experiments/pooled_rows.py results/study/paper-pusht-m results/study/table4-pusht-m-seed1 \
        --rows full iaar-no-bank

Each study directory is one training seed of the same study (``hgar study ... --seed N``, the same
demonstrations and evaluation seeds); ``--rows A B`` names the two rows by ablation. For each row it prints
each seed's success and score and their pool (success over all the episodes with its Wilson interval,
score as the mean over the runs of each evaluation seed's score, with a bootstrap interval over the
evaluation seeds); then B's score minus A's, paired on the evaluation seeds: per training seed (run k of
A against run k of B) and pooled (each seed's score averaged over the runs first). A diagnostic of past
runs, not a use of the library.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from hgar_app.study import bootstrap_ci
from hgar_policy.evaluation.evaluate import wilson


def episodes(study: Path, row: str) -> dict[int, tuple[float, bool]]:
    """Evaluation seed -> (score, success) of ``row``'s evaluation in ``study``."""
    settings = json.loads((study / "study.json").read_text())["settings"]
    names = {v["ablation"] or v["policy"] or f"lerobot:{v['lerobot']}": v["name"] for v in settings["variants"]}
    if row not in names:
        raise SystemExit(f"{study} has no row {row}; its rows: {', '.join(names)}")
    from hgar_app.study import _slug

    path = study / _slug(names[row]) / "eval" / "results.json"
    if not path.exists():
        raise SystemExit(f"{study}: {row} is not evaluated yet ({path} is missing)")
    return {e["seed"]: (e["score"], bool(e["success"])) for e in json.loads(path.read_text())["episodes"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("studies", nargs="+", type=Path, help="study directories, one per training seed")
    parser.add_argument("--rows", nargs=2, required=True, metavar=("A", "B"), help="the two rows, by ablation")
    args = parser.parse_args()
    runs = {row: [episodes(s, row) for s in args.studies] for row in args.rows}
    seeds = sorted(set.intersection(*(set(r) for rs in runs.values() for r in rs)))
    if not seeds:
        raise SystemExit("the studies share no evaluation seed")
    print(f"{len(args.studies)} training seeds, {len(seeds)} shared evaluation seeds ({seeds[0]}-{seeds[-1]})")
    pooled = {}
    for row, rs in runs.items():
        scores = np.array([[r[s][0] for s in seeds] for r in rs])  # (runs, seeds)
        wins = np.array([[r[s][1] for s in seeds] for r in rs])
        for study, sc, w in zip(args.studies, scores, wins):
            lo, hi = wilson(int(w.sum()), len(w))
            print(f"  {row:>16} {study}: success {w.mean():.0%} ({lo:.0%}-{hi:.0%}), score {sc.mean():.3f}")
        lo, hi = wilson(int(wins.sum()), wins.size)
        slo, shi = bootstrap_ci(scores.mean(0))
        print(f"  {row:>16} pooled: success {wins.mean():.0%} ({lo:.0%}-{hi:.0%}), score {scores.mean():.3f} "
              f"({slo:.3f}-{shi:.3f})")
        pooled[row] = scores
    a, b = (pooled[r] for r in args.rows)
    for study, ra, rb in zip(args.studies, a, b):
        lo, hi = bootstrap_ci(rb - ra)
        print(f"  {args.rows[1]} minus {args.rows[0]}, {study}: {np.mean(rb - ra):+.3f} ({lo:+.3f} to {hi:+.3f})")
    diff = b.mean(0) - a.mean(0)
    lo, hi = bootstrap_ci(diff)
    print(f"  {args.rows[1]} minus {args.rows[0]}, pooled: {diff.mean():+.3f} ({lo:+.3f} to {hi:+.3f})")


if __name__ == "__main__":
    main()
