"""Record gym-pusht reference trajectories into tests/data/gym_pusht_reference.npz.

    python benchmarks/record_pusht_reference.py

Creates benchmarks/.venv-gym-pusht (gym-pusht pins pymunk < 7, so it cannot share our venv) and runs
``peer_pusht_record.py`` there. The parity test (tests/test_pusht_parity.py) replays the file.
"""

import subprocess
import tempfile
from pathlib import Path

from _peer import GYM_PUSHT, HERE, peer_python

OUT = HERE.parent / "tests" / "data" / "gym_pusht_reference.npz"

if __name__ == "__main__":
    python = peer_python("gym-pusht", GYM_PUSHT)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    # write beside the target, then rename: never a half-written file
    with tempfile.TemporaryDirectory(dir=OUT.parent) as tmp:
        tmp_out = Path(tmp) / OUT.name
        subprocess.run([python, HERE / "peer_pusht_record.py", tmp_out], check=True)
        tmp_out.replace(OUT)
    print(f"saved {OUT}")
