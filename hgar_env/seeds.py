"""The episode seed ranges, each for one use, so that no figure is measured on the seeds it was chosen on.

    0 on            the demonstrations (``hgar collect``)
    100000 on       evaluation (``hgar eval``'s default, in-run evaluations of fine-tuning, the studies):
                    recipes and checkpoints are chosen here
    200000 on       reports: the figures of the README are measured here, where nothing was chosen
    300000 on       diagnostics (``experiments/``) and probes of a chain's noise
    1000000 on      fine-tuning's training episodes: slot i of a run with seed s plays
                    FINETUNE * (s + 1) + i, then + the number of slots each episode
"""

DEMOS = 0
EVAL = 100_000
REPORT = 200_000
PROBE = 300_000
FINETUNE = 1_000_000
