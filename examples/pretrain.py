"""Collect expert demonstrations and pretrain H-GAR on them by imitation, from Python.

    python examples/pretrain.py --task pusht --demos 200 --steps 6600 --out runs/pretrain/example

The same as ``hgar collect`` then ``hgar pretrain``; the checkpoint lands in ``<out>/checkpoint``. Run
again, it continues the run in ``<out>`` (to a larger ``--steps``, say).
"""

import argparse
from pathlib import Path

from hgar_env.data.collect import collect
from hgar_policy.train import TrainArgs, train


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pusht")
    p.add_argument("--demos", type=int, default=200)
    p.add_argument("--obs-mode", default="lowdim", choices=("lowdim", "pixels"))
    p.add_argument("--steps", type=int, default=6600)
    p.add_argument("--out", default="runs/pretrain/example")
    args = p.parse_args(argv)
    data = Path(args.out) / "demos.zarr"
    if not data.exists():
        collect(args.task, args.demos, data)
    resume = (Path(args.out) / "checkpoint" / "train_state.pt").exists()
    result = train(TrainArgs(task=args.task, data=str(data), out=args.out, obs_mode=args.obs_mode, steps=args.steps,
                             val_every=max(1, args.steps // 4), resume=resume, overwrite=not resume))
    print(f"pretrained {result['steps']} steps; checkpoint: {args.out}/checkpoint")


if __name__ == "__main__":
    main()
