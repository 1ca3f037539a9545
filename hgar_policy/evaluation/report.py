"""What an evaluation writes, and ``hgar compare``.

A run directory holds ``results.json`` (metrics, per-episode rows, seeds, env and policy, versions),
``episodes.csv``, ``summary.md``, ``videos/seed_<seed>.gif`` for the first episodes (with the coverage /
stage and success overlay), and for an H-GAR policy ``prediction.png``: its predicted intermediate and
goal observations beside the real future ones, with the prediction quality in ``results.json``
(PSNR / SSIM for images, keypoint RMSE in px for low-dim policies). The directory is assembled beside
its destination and renamed into place, so an interrupted run never leaves half a report.

    hgar compare runs/eval/expert-pusht runs/eval/pusht_lowdim_tiny-own --out runs/compare
"""

from __future__ import annotations

import dataclasses
import contextlib
import csv
import json
import tempfile
from pathlib import Path

import numpy as np

from hgar_env.errors import MissingInputError, UserError
from hgar_policy.runs import replace_dir

VIDEO_SIZE = 256


def write_run(results: dict, recordings: dict, out: Path, cfg=None, i3d: str | Path | None = None) -> Path:
    """The run directory ``out`` of an evaluation's ``results`` and ``recordings`` (``run_episodes``), for
    an H-GAR policy with its config ``cfg``. The episodes are written first: should the videos or the
    prediction picture fail, the directory still lands with results.json, episodes.csv and summary.md
    (results.json saying what failed), and the error is raised after."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    write_episodes_csv(tmp / "episodes.csv", results["episodes"])
    try:
        _write_media(tmp, results, recordings, cfg, i3d)
    except Exception as err:
        results["report_error"] = f"{type(err).__name__}: {err}"
        raise
    finally:
        (tmp / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
        (tmp / "summary.md").write_text(summary_markdown(results))
        replace_dir(tmp, out)
    return out


def _write_media(tmp: Path, results: dict, recordings: dict, cfg, i3d) -> None:
    """The videos, and for an H-GAR policy its prediction quality and picture, into ``tmp`` and ``results``."""
    if recordings:
        (tmp / "videos").mkdir()
        written = [write_video(tmp / "videos" / f"seed_{seed}.gif", seed, rec) for seed, rec in sorted(recordings.items())]
        results["videos"] = [str(p.relative_to(tmp)) for p in written]
    if cfg is None:
        return
    pairs = prediction_pairs(recordings, cfg)
    if not pairs:
        return
    results["prediction"] = prediction_quality(pairs, cfg, i3d)
    if predicts_pictures(cfg):
        prediction_figure(tmp / "prediction.png", pairs, cfg)
    else:
        results["prediction"]["figure"] = None  # state vectors (joint angles, object poses) have no picture


def write_episodes_csv(path: Path, rows: list[dict]) -> Path:
    """One row per episode (``Episode`` as a dict), each stage's completion and its first step as columns."""
    stage_names = list(dict.fromkeys(k for r in rows for k in r["stages"]))
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["seed", "success", "score", "return", "length", "terminated", "truncated", "first_success",
                         *[f"stage_{k}" for k in stage_names], *[f"stage_{k}_step" for k in stage_names]])
        for r in rows:
            writer.writerow([r["seed"], int(r["success"]), r["score"], r["ret"], r["length"], int(r["terminated"]),
                             int(r["truncated"]), r["first_success"], *[int(r["stages"].get(k, False)) for k in stage_names],
                             *[r.get("stage_steps", {}).get(k) for k in stage_names]])
    return path


def predicts_pictures(cfg) -> bool:
    """Whether what a policy of ``cfg`` predicts can be drawn: frames (pixels) or PushT's keypoints (a
    low-dim vector of image coordinates); a state vector (ALOHA's joints and object poses) cannot."""
    return cfg.obs_mode == "pixels" or not cfg.state_keys


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot write {type(x).__name__} to JSON")


# -- text ----------------------------------------------------------------------------------------------
def summary_line(results: dict) -> str:
    m, s = results["metrics"], results["seeds"]
    lo, hi = m["success_ci95"]
    seeds = f"{s['count']} seed{'s' if s['count'] != 1 else ''} from {s['start']}"
    parts = [f"{results['env_id']}, {seeds}: success {m['success_rate']:.0%} "
             f"(95% CI {lo:.0%}-{hi:.0%})"]
    if "score" in m:
        parts.append(f"score {m['score']:.3f}")
    parts.append(f"mean length {m['mean_length']:.0f}")
    for name, rate in m.get("stage_rates", {}).items():
        lo, hi = m.get("stage_ci95", {}).get(name, (0.0, 1.0))
        parts.append(f"{name} {rate:.0%} ({lo:.0%}-{hi:.0%})")
    t = results.get("timing", {})
    if "latency_ms_per_chunk_median" in t:
        parts.append(f"{t['latency_ms_per_chunk_median']:.1f} ms/chunk")
    return ", ".join(parts)


def summary_markdown(results: dict) -> str:
    m, t, pol = results["metrics"], results["timing"], results["policy"]
    lines = [f"# Evaluation of {pol.get('path', pol['kind'])} on {results['env_id']}", ""]
    if results.get("command"):
        lines += ["```", results["command"], "```", ""]
    lines += [f"{results['seeds']['count']} episodes, seeds {results['seeds']['start']} onwards, "
              f"{results['num_envs']} {results['vectorization']} envs, at most {results['max_episode_steps']} steps.", "",
              "| metric | value |", "|---|---|"]
    lo, hi = m["success_ci95"]
    lines.append(f"| success rate (is_success at any step) | {m['success_rate']:.1%} (95% Wilson CI {lo:.1%} to {hi:.1%}) |")
    if "score" in m:
        lines.append(f"| score (mean per-episode max clip(coverage / threshold)) | {m['score']:.3f} |")
    n = m["episodes"]
    for i, (name, rate) in enumerate(m.get("stage_rates", {}).items(), 1):
        lo, hi = m.get("stage_ci95", {}).get(name, (0.0, 1.0))
        step = m.get("stage_median_step", {}).get(name)
        when = f"; first done at step {step:.0f} (median)" if step is not None else ""
        lines.append(f"| stage {i}, {name}: completed (with every earlier stage) | {round(rate * n)}/{n}, "
                     f"{rate:.1%} (95% Wilson CI {lo:.1%} to {hi:.1%}){when} |")
    lines += [f"| mean return | {m['mean_return']:.2f} |",
              f"| episode length, mean / median | {m['mean_length']:.1f} / {m['median_length']:.0f} |",
              f"| ended by termination / by time limit | {m['terminated']} / {m['truncated']} |"]
    if "latency_ms_per_chunk_median" in t:
        lines.append(f"| policy latency per chunk, median | {t['latency_ms_per_chunk_median']:.1f} ms |")
    lines.append(f"| wall time | {t['wall_s']:.0f} s ({t['env_steps_per_s']:.0f} env steps/s) |")
    pred = results.get("prediction")
    if pred:
        lines += ["", "Prediction of future observations (predicted vs real, per future frame):", "",
                  "| offset | " + " | ".join(k for k in pred["per_offset"][0] if k != "offset") + " |",
                  "|---|" + "---|" * (len(pred["per_offset"][0]) - 1)]
        for row in pred["per_offset"]:
            lines.append(f"| t+{row['offset']} | " + " | ".join(f"{v:.3f}" for k, v in row.items() if k != "offset") + " |")
        if pred.get("fvd") is not None:
            lines += ["", f"FVD over {pred['predictions']} predicted clips of {pred['fvd_clip_frames']} frames: {pred['fvd']:.1f}"]
        if pred.get("figure", "prediction.png") is None:
            lines += ["", "No prediction picture: this policy predicts state vectors (joint angles, object poses), "
                      "not frames or keypoints; their error is in the table above."]
        else:
            lines += ["", "![goal and intermediate prediction](prediction.png)"]
    if results.get("report_error"):
        lines += ["", f"The videos and prediction picture failed: {results['report_error']}"]
    for video in results.get("videos", []):
        lines += ["", f"![{video}]({video})"]
    return "\n".join(lines) + "\n"


# -- videos --------------------------------------------------------------------------------------------
def write_video(path: Path, seed: int, rec: dict) -> Path:
    import imageio.v3 as iio
    from PIL import Image, ImageDraw

    frames = []
    success = False
    for k, (frame, info) in enumerate(zip(rec["frames"], rec["infos"])):
        img = Image.fromarray(np.asarray(frame)).resize((VIDEO_SIZE, VIDEO_SIZE))
        draw = ImageDraw.Draw(img)
        success = success or bool(info.get("is_success"))
        text = f"seed {seed}  t {k}"
        if info.get("coverage") is not None:
            text += f"  coverage {float(info['coverage']):.2f}"
        if info.get("stages"):
            text += f"  stage {int(info.get('stage', 0))}/{len(info['stages'])}"
        draw.rectangle((0, 0, VIDEO_SIZE, 14), fill=(0, 0, 0))
        draw.text((3, 2), text, fill=(255, 255, 255))
        if success:
            draw.text((VIDEO_SIZE - 58, 2), "SUCCESS", fill=(80, 255, 80))
        frames.append(np.asarray(img))
    iio.imwrite(path, np.stack(frames), duration=100, loop=0)  # 10 Hz, as the env's control
    return path


# -- predicted future observations ---------------------------------------------------------------------
def prediction_pairs(recordings: dict, cfg) -> list[dict]:
    """Each prediction whose future frames all lie inside its episode, with the real ones in the form the
    policy predicts them (``observation_target``: the cameras side by side, or the low-dim vector)."""
    from hgar_policy.policy import observation_target

    offsets = list(cfg.future_offsets)
    pairs = []
    for seed, rec in sorted(recordings.items()):
        obs, frames = rec["obs"], rec["frames"]
        for t, pred in rec["predictions"]:
            if t < 0 or t + offsets[-1] >= len(obs):
                continue
            pairs.append({"seed": seed, "t": t, "offsets": offsets, "pred": pred,
                          "real": np.stack([observation_target(cfg, obs[t + o]) for o in offsets]),
                          "render": [frames[t + o] for o in offsets]})
    return pairs


def prediction_quality(pairs: list[dict], cfg, i3d: str | Path | None = None) -> dict:
    """Predicted against real future observations, per offset: PSNR (dB) and SSIM for frames, the RMSE for
    low-dim vectors (``rmse_px`` for PushT's keypoints, ``rmse`` in the state's own units otherwise)."""
    offsets, obs_mode = pairs[0]["offsets"], cfg.obs_mode
    rows = []
    if obs_mode == "pixels":
        import torch
        from torchmetrics.functional.image import structural_similarity_index_measure as ssim

        pred = torch.as_tensor(np.stack([p["pred"] for p in pairs])).float() / 255  # (P, F, H, W, 3)
        real = torch.as_tensor(np.stack([p["real"] for p in pairs])).float() / 255
        for j, off in enumerate(offsets):
            a, b = pred[:, j].permute(0, 3, 1, 2), real[:, j].permute(0, 3, 1, 2)
            mse = ((a - b) ** 2).flatten(1).mean(1).clamp(min=1e-10)
            rows.append({"offset": off, "psnr_db": float((10 * torch.log10(1 / mse)).mean()),
                         "ssim": float(ssim(a, b, data_range=1.0))})
    else:  # predicted observation vectors: keypoints (px) or a state
        pred, real = np.stack([p["pred"] for p in pairs]), np.stack([p["real"] for p in pairs])
        key = "rmse" if cfg.state_keys else "rmse_px"
        for j, off in enumerate(offsets):
            rows.append({"offset": off, key: float(np.sqrt(((pred[:, j] - real[:, j]) ** 2).mean()))})
    out = {"predictions": len(pairs), "per_offset": rows}
    if obs_mode == "pixels" and i3d is not None:
        out["fvd"] = fvd(np.stack([p["pred"] for p in pairs]), np.stack([p["real"] for p in pairs]), i3d)
        out["fvd_clip_frames"] = len(offsets)
    elif obs_mode == "pixels":
        out["fvd"] = None  # needs an I3D checkpoint given by local path (--fvd-i3d); none can be downloaded here
    return out


def fvd(pred: np.ndarray, real: np.ndarray, i3d: str | Path) -> float:
    """Frechet video distance between predicted and real clips (P, T, H, W, 3) uint8, with an I3D feature
    extractor saved as TorchScript at the local path ``i3d``: it is called on (P, 3, T, 224, 224) floats
    in [-1, 1] and returns (P, D) features."""
    import torch
    import torch.nn.functional as F

    path = Path(i3d)
    if not path.exists():
        raise MissingInputError(f"no I3D checkpoint at {path}")
    try:
        model = torch.jit.load(str(path), map_location="cpu").eval()
    except RuntimeError as err:
        raise UserError(f"{path}: not a TorchScript I3D feature extractor ({err})") from err

    def features(clips: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(clips).float().div(127.5).sub(1.0)  # (P, T, H, W, 3)
        P, T = x.shape[:2]
        x = F.interpolate(x.flatten(0, 1).permute(0, 3, 1, 2), size=(224, 224), mode="bilinear", align_corners=False)
        with torch.no_grad():
            return model(x.view(P, T, 3, 224, 224).transpose(1, 2)).double().numpy()  # (P, D)

    return frechet_distance(features(pred), features(real))


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """||mu_a - mu_b||^2 + tr(C_a + C_b - 2 (C_a C_b)^(1/2)) between Gaussians fitted to the rows of a and b."""
    mu_a, mu_b = a.mean(0), b.mean(0)
    ca, cb = np.atleast_2d(np.cov(a, rowvar=False)), np.atleast_2d(np.cov(b, rowvar=False))
    # tr((C_a C_b)^(1/2)) is the sum of the square roots of C_a C_b's eigenvalues (real, >= 0 in theory)
    root_trace = np.sqrt(np.clip(np.linalg.eigvals(ca @ cb).real, 0, None)).sum()
    return float(((mu_a - mu_b) ** 2).sum() + np.trace(ca) + np.trace(cb) - 2 * root_trace)


@contextlib.contextmanager
def figure(path: Path, size: tuple[float, float] = (5.5, 3.2), grid: tuple[int, int] | None = None, dpi: int = 110):
    """``with figure(path) as (fig, ax):`` a matplotlib figure (Agg, no display needed) that is laid out,
    saved to ``path`` and closed on leaving; ``ax`` is one axes, or with ``grid`` (rows, cols) a 2-D
    array of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = grid or (1, 1)
    fig, ax = plt.subplots(rows, cols, figsize=size, squeeze=grid is None)
    try:
        yield fig, ax
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


def prediction_figure(path: Path, pairs: list[dict], cfg) -> Path:
    pair = pairs[1] if len(pairs) > 1 else pairs[0]  # one made mid-episode, once the T is moving
    n_frames = len(pair["offsets"])
    titles = [f"t+{o}" for o in pair["offsets"][:-1]] + [f"goal t+{pair['offsets'][-1]}"]
    pixels = cfg.obs_mode == "pixels"
    size = (2.2 * n_frames, 4.6) if pixels else (2.6 * n_frames, 2.9)
    with figure(path, size, grid=(2 if pixels else 1, n_frames), dpi=100) as (fig, axes):
        if pixels:
            for j in range(n_frames):
                axes[0, j].imshow(pair["pred"][j])
                axes[1, j].imshow(pair["real"][j])
                axes[0, j].set_title(titles[j], fontsize=9)
            axes[0, 0].set_ylabel("predicted")
            axes[1, 0].set_ylabel("real")
        else:  # keypoints: predicted (red) and real (green) T keypoints over the real future frame
            for j in range(n_frames):
                frame = np.asarray(pair["render"][j])
                scale = frame.shape[0] / 512.0
                pred, real = pair["pred"][j].reshape(-1, 2) * scale, pair["real"][j].reshape(-1, 2) * scale
                axes[0, j].imshow(frame)
                axes[0, j].scatter(real[:, 0], real[:, 1], s=10, c="lime", label="real")
                axes[0, j].scatter(pred[:, 0], pred[:, 1], s=14, c="red", marker="x", label="predicted")
                axes[0, j].set_title(titles[j], fontsize=9)
            axes[0, 0].legend(fontsize=7, loc="lower left")
        for ax in axes.ravel():
            ax.set_xticks([])
            ax.set_yticks([])
        fig.suptitle(f"seed {pair['seed']}, predicted at step {pair['t']}", fontsize=10)
    return path


# -- several runs --------------------------------------------------------------------------------------
def _paired(first: dict, other: dict) -> str:
    """Seed by seed against the first run: how many episodes succeed here and not there, and the reverse;
    '-' unless both ran the same env on the same seeds."""
    if other is first or first["env_id"] != other["env_id"] or first["seeds"] != other["seeds"]:
        return "-"
    theirs = {e["seed"]: e["success"] for e in first["episodes"]}
    if {e["seed"] for e in other["episodes"]} != set(theirs):
        return "-"
    won = sum(e["success"] and not theirs[e["seed"]] for e in other["episodes"])
    lost = sum(theirs[e["seed"]] and not e["success"] for e in other["episodes"])
    return f"+{won} / -{lost}"


def compare(runs: list[Path], out: Path, labels: list[str] | None = None, overwrite: bool = False) -> Path:
    """One table (compare.md) and one bar plot (compare.png) of several evaluation runs, with each stage's
    rate where the task has stages and, for runs on the first run's seeds, the episodes won and lost
    against it seed by seed. ``out`` holding a comparison of other runs is refused unless ``overwrite``, and
    one holding anything else always is."""
    results = []
    for run in runs:
        f = Path(run) / "results.json"
        if not f.exists():
            raise MissingInputError(f"{run}: no results.json (not an evaluation run directory)")
        results.append(json.loads(f.read_text()))
    labels = labels or [Path(r).name for r in runs]
    if len(labels) != len(runs):
        raise UserError(f"{len(labels)} labels for {len(runs)} runs")
    out = Path(out)
    made = {"runs": [str(Path(r).resolve()) for r in runs], "labels": labels}
    if out.exists():
        if not out.is_dir() or (not (out / "compare.md").exists() and any(out.iterdir())):
            raise UserError(f"{out} holds something that is not a comparison (never replaced); give another --out")
        held = out / "compare.json"
        if (out / "compare.md").exists() and not overwrite and (
                not held.exists() or json.loads(held.read_text()) != made):
            raise UserError(f"{out} already holds a comparison of other runs; give another --out, or --overwrite "
                            "to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    lines = ["| run | env | seeds | success rate (95% CI) | stages (95% CI) | score | mean length | against the first, seed by seed |",
             "|---|---|---|---|---|---|---|---|"]
    for label, r in zip(labels, results):
        m = r["metrics"]
        lo, hi = m["success_ci95"]
        score = f"{m['score']:.3f}" if "score" in m else "-"
        stages = "; ".join(f"{name} {rate:.0%} ({m['stage_ci95'][name][0]:.0%}-{m['stage_ci95'][name][1]:.0%})"
                           for name, rate in m.get("stage_rates", {}).items()) or "-"
        lines.append(f"| {label} | {r['env_id']} | {r['seeds']['count']} from {r['seeds']['start']} | "
                     f"{m['success_rate']:.1%} ({lo:.1%}-{hi:.1%}) | {stages} | {score} | {m['mean_length']:.1f} | "
                     f"{_paired(results[0], r)} |")
    (tmp / "compare.md").write_text("\n".join(lines) + "\n\n![compare](compare.png)\n")
    (tmp / "compare.json").write_text(json.dumps(made, indent=1))
    x = np.arange(len(results))
    rates = np.array([r["metrics"]["success_rate"] for r in results])
    ci = np.array([r["metrics"]["success_ci95"] for r in results])
    with figure(tmp / "compare.png", (1.6 + 1.3 * len(results), 3.4)) as (_, ax):
        ax.bar(x - 0.2, rates, 0.4, yerr=[rates - ci[:, 0], ci[:, 1] - rates], capsize=3, label="success rate (95% CI)")
        if all("score" in r["metrics"] for r in results):
            ax.bar(x + 0.2, [r["metrics"]["score"] for r in results], 0.4, label="score")
        ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=8)
    replace_dir(tmp, out)
    return out


@dataclasses.dataclass
class CompareArgs:
    """``hgar compare``'s options."""

    runs: list[str] = dataclasses.field(metadata={"positional": True})
    """evaluation run directories written by hgar eval"""
    labels: list[str] | None = None
    """one label per run (default: the directories' names)"""
    out: str = "runs/compare"
    """output directory for compare.md, compare.png and compare.json (the runs and labels compared)"""
    overwrite: bool = False
    """replace the comparison of other runs that --out holds (a directory holding anything else is never replaced)"""


def cli(args: CompareArgs) -> int:
    """``hgar compare``: the table and the plot, printed and written."""
    try:
        out = compare([Path(r) for r in args.runs], Path(args.out), args.labels, args.overwrite)
    except KeyError as err:
        raise UserError(f"a results.json lacks {err} (not written by hgar eval?)") from err
    print((out / "compare.md").read_text())
    print(f"wrote {out / 'compare.md'} and {out / 'compare.png'}")
    return 0
