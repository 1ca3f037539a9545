"""Where a pixel policy loses the objects' positions (issue 51): probe each object's position from what
the policy computes of its frames, on held-out episodes.

    python experiments/probe_positions.py runs/pretrain/aloha_mouse_pixels/checkpoint runs/demos/aloha-mouse.zarr
    python experiments/probe_positions.py CHECKPOINT DATA --every 8 --out runs/probe/mouse.json

The objects are those whose position the demonstrations' state records: on ALOHA each ``<name>_x``,
``<name>_y`` (and ``_z``) of the environment state (the mouse, the cube and toy, the drawer's handle) and
each object's heading (``<name>_cos2yaw``, ``_sin2yaw``: twice its yaw, as a grasp across it does not
tell its ends apart), on PushT the block's x and y. Each is regressed from

- ``tokens``: the policy's observation tokens of the step's frame, every camera's, flattened: for the VAE
  encoder its latents cut into patches; for the keypoint encoder (``--encoder keypoints``) each camera's
  keypoints and their features;
- ``vae``: for a keypoint policy, also the VAE latents of the frame (what the VAE encoder's tokens are);
- ``context``: the backbone's coarse action latent (what the action heads read), from the step's
  observation history with the agent's joints set to the dataset's mean, so that only the frames can
  tell where an object is;

with a ridge regression (its penalty chosen on a fifth of the training episodes) and a small MLP (two
hidden layers of 256), fitted on 80 % of the episodes and scored on the other 20 %. The printed table is
R² per object coordinate on those held-out frames (1: the position is all there; 0: no better than the
mean). A diagnostic of past runs, not a use of the library.

Once the arm moves, it moves toward the object, so the arm's own place in a frame tells where the object
lies: a view may hold the object's position through the arm alone. ``--before K`` probes only each
episode's first K steps (``--before 1 --every 1``: the first frames, where the arm stands at its home
pose in every episode and the object is the only thing that differs).

    python experiments/probe_positions.py CHECKPOINT DATA --every 1 --before 1
"""

import argparse
import json
import re
from pathlib import Path

import numpy as np
import torch

from hgar_env.aloha.base import yaw_of
from hgar_env.data.dataset import load
from hgar_policy.data import camera_images, environment_state_names
from hgar_policy.policy import HGARPolicy
from hgar_policy.vae import images_to_tensor


def targets(demos) -> dict[str, np.ndarray]:
    """Object coordinate name -> its column of the dataset's state, from its recorded convention."""
    convention = demos.attrs["state_convention"]
    if convention.startswith("agent_x"):  # PushT: agent_x, agent_y, block_x, block_y, block_angle
        return {"block_x": 2, "block_y": 3}
    names = ["agent_pos"] * 7 + environment_state_names(demos.attrs)
    return {n: i for i, n in enumerate(names) if re.fullmatch(r".+_[xyz]", n)}


def headings(demos) -> dict[str, tuple[int, int, int, int]]:
    """ALOHA object name -> the state's columns of its quaternion (qw, qx, qy, qz); none on PushT."""
    convention = demos.attrs["state_convention"]
    if convention.startswith("agent_x"):
        return {}
    names = ["agent_pos"] * 7 + environment_state_names(demos.attrs)
    index = {n: i for i, n in enumerate(names)}
    return {n[:-3]: tuple(index[n[:-3] + q] for q in ("_qw", "_qx", "_qy", "_qz"))
            for n in names if n.endswith("_qw") and all(n[:-3] + q in index for q in ("_qx", "_qy", "_qz"))}


def target_values(demos, steps: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The probed coordinates of each step: each object's position, and on ALOHA its heading about the
    vertical as cos and sin of twice its yaw (a grasp across the object is the same turned by 180°)."""
    state = demos.data["state"][:][steps].astype(np.float64)
    cols = targets(demos)
    names, values = list(cols), [state[:, list(cols.values())]]
    for obj, (w, x, y, z) in headings(demos).items():
        yaw = np.array([yaw_of(q) for q in state[:, [w, x, y, z]]])
        names += [f"{obj}_cos2yaw", f"{obj}_sin2yaw"]
        values.append(np.stack([np.cos(2 * yaw), np.sin(2 * yaw)], 1))
    return names, np.concatenate(values, 1)


def _history(step: int, start: int, offsets: list[int]) -> list[int]:
    return [max(start, step + o) for o in offsets]


@torch.no_grad()
def features(policy: HGARPolicy, demos, steps: np.ndarray, batch: int = 128) -> dict[str, np.ndarray]:
    """The two probed views of each step in ``steps`` (see the module docstring)."""
    cfg = policy.cfg
    images = [camera_images(demos, cam) for cam in cfg.cameras]  # per camera: (frames, per-step index)
    ends = demos.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    episode = np.searchsorted(ends, steps, side="right")
    joints = demos.data["agent_pos"] if "agent_pos" in demos.data else demos.data["state"][:, :2]  # PushT: the agent's x, y
    mean_joints = joints.mean(axis=0)
    out = {"tokens": [], "context": [], **({"vae": []} if cfg.encoder == "keypoints" else {})}
    for i in range(0, len(steps), batch):
        rows = steps[i : i + batch]
        hist = np.array([_history(s, starts[e], cfg.obs_offsets) for s, e in zip(rows, episode[i : i + batch])])
        frames = np.stack([img[idx[hist]] for img, idx in images], axis=2)  # (B, To, cameras, H, W, 3)
        same = np.broadcast_to(mean_joints, (*hist.shape, mean_joints.shape[0])).astype(np.float32)
        tokens, agent = policy.observation_inputs(torch.as_tensor(frames), torch.as_tensor(same))
        out["tokens"].append(tokens[:, -1].flatten(1).numpy())
        if "vae" in out:  # the last frame's every camera through the VAE, flattened per step
            last = torch.as_tensor(frames[:, -1].reshape(-1, *frames.shape[-3:]))
            out["vae"].append(policy.vae.encode(images_to_tensor(last)).reshape(len(rows), -1).numpy())
        _, coarse = policy.net.encode(tokens, policy.instruction_inputs(len(rows)), agent)
        out["context"].append(coarse.flatten(1).numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def r2(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    return 1 - ((pred - true) ** 2).sum(0) / ((true - true.mean(0)) ** 2).sum(0)


def ridge(x_tr, y_tr, x_te, penalty: float) -> np.ndarray:
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    w = np.linalg.solve(a.T @ a + penalty * len(a) * np.eye(a.shape[1]), a.T @ (y_tr - y_tr.mean(0)))
    return b @ w + y_tr.mean(0)


def fit_ridge(x_tr, y_tr, x_te, inner: np.ndarray) -> np.ndarray:
    """Ridge, its penalty the one of a grid that scores best on the training episodes in ``inner``."""
    fit, val = ~inner, inner
    best = max((1e-4, 1e-3, 1e-2, 1e-1, 1.0), key=lambda p: r2(ridge(x_tr[fit], y_tr[fit], x_tr[val], p), y_tr[val]).mean())
    return ridge(x_tr, y_tr, x_te, best)


def fit_mlp(x_tr, y_tr, x_te, steps: int = 3000, seed: int = 0) -> np.ndarray:
    torch.manual_seed(seed)
    mu, sd, ym, ys = x_tr.mean(0), x_tr.std(0) + 1e-6, y_tr.mean(0), y_tr.std(0) + 1e-9
    xt, yt = torch.as_tensor((x_tr - mu) / sd, dtype=torch.float32), torch.as_tensor((y_tr - ym) / ys, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, 256),
                              torch.nn.GELU(), torch.nn.Linear(256, yt.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(xt), (256,), generator=gen)
        loss = ((net(xt[idx]) - yt[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return net(torch.as_tensor((x_te - mu) / sd, dtype=torch.float32)).numpy() * ys + ym


def probe(checkpoint: str, data: str, every: int = 4, seed: int = 0, mlp_steps: int = 3000,
          before: int | None = None) -> dict:
    """R² per view, regressor and object coordinate on held-out episodes; ``before``: only each episode's
    steps before that one."""
    policy = HGARPolicy.from_pretrained(checkpoint).eval()
    if policy.cfg.obs_mode != "pixels":
        raise SystemExit(f"{checkpoint} is a {policy.cfg.obs_mode} policy: the probe reads a pixel policy's frames")
    demos = load(data)
    rng = np.random.default_rng(seed)
    held = rng.permutation(demos.n_episodes)[: max(1, demos.n_episodes // 5)]
    steps = np.arange(0, demos.n_steps, every)
    episode = np.searchsorted(demos.episode_ends, steps, side="right")
    if before is not None:  # each episode's first steps only
        first = np.concatenate([[0], demos.episode_ends[:-1]])
        keep = steps - first[episode] < before
        steps, episode = steps[keep], episode[keep]
    test = np.isin(episode, held)
    inner = np.isin(episode[~test], rng.permutation(np.setdiff1d(np.arange(demos.n_episodes), held))[: max(1, demos.n_episodes // 5)])
    cols, y = target_values(demos, steps)
    views = features(policy, demos, steps)
    result = {"checkpoint": checkpoint, "data": data, "before": before,
              "frames": {"train": int((~test).sum()), "test": int(test.sum())},
              "objects": list(cols), "r2": {}}
    for view, x in views.items():
        x = x.astype(np.float64)
        for name, fit in (("ridge", lambda: fit_ridge(x[~test], y[~test], x[test], inner)),
                          ("mlp", lambda: fit_mlp(x[~test], y[~test], x[test], mlp_steps))):
            result["r2"][f"{view}/{name}"] = dict(zip(cols, np.round(r2(fit(), y[test]), 3).tolist()))
    return result


def table(result: dict) -> str:
    lines = ["| view / probe | " + " | ".join(result["objects"]) + " |", "|---" * (len(result["objects"]) + 1) + "|"]
    lines += [f"| {k} | " + " | ".join(f"{v[o]:.3f}" for o in result["objects"]) + " |" for k, v in result["r2"].items()]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a pixel policy's checkpoint directory")
    parser.add_argument("data", help="the demonstrations it was trained on (or others of its task)")
    parser.add_argument("--every", type=int, default=4, help="probe every Nth step (default 4)")
    parser.add_argument("--mlp-steps", type=int, default=3000, help="the MLP probe's Adam steps (default 3000)")
    parser.add_argument("--before", type=int, help="probe only each episode's first K steps (1: its first frame)")
    parser.add_argument("--out", help="also write the figures here as JSON")
    args = parser.parse_args()
    if args.every < 1 or args.mlp_steps < 1 or (args.before is not None and args.before < 1):
        parser.error("--every, --mlp-steps and --before must be at least 1")
    result = probe(args.checkpoint, args.data, args.every, mlp_steps=args.mlp_steps, before=args.before)
    print(f"{result['frames']['train']} training and {result['frames']['test']} held-out frames; R² on the held-out:")
    print(table(result))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
