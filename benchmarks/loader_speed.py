"""Training windows per second from a collected dataset (hgar_env.data.dataset.Windows).

    hgar collect --task pusht --episodes 200      # writes runs/demos/pusht.zarr
    python benchmarks/loader_speed.py [runs/demos/pusht.zarr]

Batches of 64 windows of To = 2 images and states and H = 16 actions (the tiny preset's shapes), drawn
at random, as a training loop reads them.
"""

import sys
import time

import numpy as np

from hgar_env.data import dataset

if __name__ == "__main__":
    path = sys.argv[1] if len(sys.argv) > 1 else "runs/demos/pusht.zarr"
    start = time.perf_counter()
    demos = dataset.load(path)
    print(f"loaded {demos.n_episodes} episodes, {demos.n_steps} steps in {time.perf_counter() - start:.1f} s")
    windows = dataset.Windows(demos, {"img": range(-1, 1), "state": range(-1, 1), "action": range(0, 16)})
    rng = np.random.default_rng(0)
    times = []
    for _ in range(7):
        start = time.perf_counter()
        for _ in range(100):
            windows.get(rng.integers(0, len(windows), 64))
        times.append((time.perf_counter() - start) / 100)
    per_batch = sorted(times)[len(times) // 2]
    print(f"batch of 64: {per_batch * 1e3:.2f} ms (median of 7), {64 / per_batch:,.0f} windows/s")
