"""Separate virtual environments for the peers we measure against (their pins clash with ours)."""

from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

HERE = Path(__file__).resolve().parent

# gym-pusht 0.1.8 pins pymunk < 7 and needs pygame, shapely and OpenCV.
GYM_PUSHT = ("gym-pusht==0.1.8",)
# gym-aloha 0.1.5 pins mujoco < 3.9 and dm_control 1.0.x.
GYM_ALOHA = ("gym-aloha==0.1.5",)


def peer_python(name: str, requirements: tuple[str, ...]) -> Path:
    """Python of ``benchmarks/.venv-<name>``, created with ``requirements`` on first use."""
    root = HERE / f".venv-{name}"
    python = root / "bin" / "python"
    stamp = root / "requirements.txt"
    if not (python.exists() and stamp.exists() and stamp.read_text() == "\n".join(requirements)):
        print(f"creating {root} with {' '.join(requirements)} (once)", file=sys.stderr)
        venv.create(root, with_pip=True, clear=True)
        subprocess.run([python, "-m", "pip", "install", "-q", *requirements], check=True)
        stamp.write_text("\n".join(requirements))
    return python
