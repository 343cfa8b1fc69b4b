"""The evaluation report of a trajectory: metrics to JSON and Markdown, plot to PNG."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .plot import plot_trajectories
from .trajectory_metrics import associate_and_align, ate, kitti_odometry_error, rpe


def evaluate_trajectory(est: tuple[np.ndarray, np.ndarray], gt: tuple[np.ndarray, np.ndarray],
                        align: str = "se3", max_diff_s: float = 0.01, name: str = "trajectory") -> tuple[dict, object]:
    """All trajectory metrics of an estimate against ground truth -> (report dict, association)."""
    assoc = associate_and_align(est, gt, align=align, max_diff_s=max_diff_s)
    gt_poses = np.array(assoc.gt.poses_se3)
    report = {
        "name": name,
        "poses": {"estimate": int(len(est[0])), "ground_truth": int(len(gt[0])), "matched": int(len(assoc.stamps_ns))},
        "duration_s": float((assoc.stamps_ns[-1] - assoc.stamps_ns[0]) / 1e9),
        "alignment": {"kind": align, "scale": assoc.scale, "T_gt_est": assoc.T_gt_est.tolist()},
        "ate_m": ate(assoc),
        "rpe_1_frame": rpe(assoc, 1, "frames"),
        # The devkit's metric, on the unaligned estimate (relative poses need no alignment).
        "kitti": kitti_odometry_error(gt_poses, np.array(assoc.est_unaligned.poses_se3)),
    }
    return report, assoc


def _fmt(v, unit: str = "") -> str:
    return "n/a" if v is None else f"{v:.4g}{unit}"


def to_markdown(report: dict) -> str:
    a, k, r = report["ate_m"], report["kitti"], report["rpe_1_frame"]
    lines = [
        f"# Evaluation: {report['name']}",
        "",
        f"{report['poses']['matched']} matched poses over {report['duration_s']:.1f} s "
        f"({report['poses']['estimate']} estimated, {report['poses']['ground_truth']} ground truth); "
        f"alignment {report['alignment']['kind']} (scale {report['alignment']['scale']:.4f}).",
        "",
        "| metric | value |",
        "|---|---|",
        f"| ATE RMSE | {_fmt(a['rmse'], ' m')} |",
        f"| ATE mean / median / max | {_fmt(a['mean'])} / {_fmt(a['median'])} / {_fmt(a['max'])} m |",
        f"| RPE (1 frame) translation RMSE | {_fmt(r['translation_m']['rmse'], ' m')} |",
        f"| RPE (1 frame) rotation RMSE | {_fmt(r['rotation_deg']['rmse'], ' deg')} |",
        f"| KITTI translational error | {_fmt(k['translation_pct'], ' %')} |",
        f"| KITTI rotational error | {_fmt(k['rotation_deg_per_100m'], ' deg/100 m')} |",
        f"| path length | {k['path_length_m']:.1f} m ({k['segments']} KITTI segments) |",
    ]
    if k.get("note"):
        lines += ["", f"KITTI metric: {k['note']}."]
    if "plot" in report:
        lines += ["", f"![trajectory]({Path(report['plot']).name})"]
    return "\n".join(lines) + "\n"


def write_report(report: dict, assoc, out_dir: str | Path) -> dict[str, Path]:
    """Write report.json, report.md and trajectory.png into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = plot_trajectories(assoc, out / "trajectory.png", title=report["name"])
    report = {**report, "plot": str(png)}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(to_markdown(report))
    return {"json": out / "report.json", "markdown": out / "report.md", "plot": png}
