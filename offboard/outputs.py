"""What ``lsg offboard run`` writes into its output folder:

- ``trajectory.tum`` / ``trajectory.kitti`` (+ ``trajectory_times.txt``): the optimised keyframe poses
  (T_world_cam); ``trajectory_onboard.tum``: the poses the drone kept, for comparison;
- ``submaps/submap_NNNN.ply``: each submap's Gaussians moved into the optimised frame (3DGS layout);
- ``loops.csv``: every verified candidate (query, match, score, matches, inliers, the render check, residual,
  sigmas, accepted or why not, refined or why not);
- ``trajectory.png``: top view before / after with the accepted loops drawn (and the ground truth when given);
- ``report.md`` and ``summary.json``: counts, time per stage, the ground-truth evaluation when given.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from onboard.io.atomic import replace_file  # noqa: E402
from onboard.io.trajectory_files import write_kitti_poses, write_kitti_times, write_tum  # noqa: E402
from onboard.splat.ply import ply_bytes  # noqa: E402
from onboard.submap.format import submap_folder  # noqa: E402

from .run import OffboardResult  # noqa: E402

LOOP_COLUMNS = ("query", "match", "query_submaps", "match_submaps", "score", "matches", "inliers", "accepted",
                "reason", "render_psnr_db", "render_coverage", "refined", "refine_reason", "rms_px", "correction_m",
                "correction_deg", "sigma_rot_deg", "sigma_m")


def loop_rows(result: OffboardResult) -> list[dict]:
    kf = result.keyframes
    rows = []
    for lp in result.loops:
        q, m = kf.nodes[lp.query], kf.nodes[lp.match]
        rows.append({"query": q.keyframe_id, "match": m.keyframe_id,
                     "query_submaps": " ".join(map(str, q.submaps)), "match_submaps": " ".join(map(str, m.submaps)),
                     "score": round(lp.score, 4), "matches": lp.matches, "inliers": lp.inliers,
                     "accepted": lp.accepted, "reason": lp.reason, "render_psnr_db": round(lp.render_psnr_db, 2),
                     "render_coverage": round(lp.render_coverage, 3), "refined": lp.refined,
                     "refine_reason": lp.refine_reason, "rms_px": round(lp.rms_px, 3),
                     "correction_m": round(lp.correction_m, 3), "correction_deg": round(lp.correction_deg, 3),
                     "sigma_rot_deg": round(float(np.degrees(lp.sigmas[0])), 4) if lp.sigmas is not None else "",
                     "sigma_m": round(float(lp.sigmas[3]), 4) if lp.sigmas is not None else ""})
    return rows


def plot_loops(result: OffboardResult, path: Path, ground_truth_aligned: Optional[np.ndarray] = None) -> Path:
    """Top view (the two axes of largest extent) of the onboard and optimised keyframe positions, loops drawn."""
    before, after = result.poses_before[:, :3, 3], result.poses_after[:, :3, 3]
    a, b = np.argsort(np.ptp(after, axis=0))[::-1][:2]
    fig, ax = plt.subplots(figsize=(9, 8))
    if ground_truth_aligned is not None:
        ax.plot(ground_truth_aligned[:, a], ground_truth_aligned[:, b], "k-", lw=1.5, label="ground truth")
    ax.plot(before[:, a], before[:, b], "-", color="tab:orange", lw=1.0, label="onboard")
    ax.plot(after[:, a], after[:, b], "-", color="tab:blue", lw=1.2, label="after loop closure")
    for n, lp in enumerate(result.accepted):  # before: the two ends apart (the drift); after: one place
        ax.plot(before[[lp.query, lp.match], a], before[[lp.query, lp.match], b], "-", color="tab:green", lw=0.6,
                alpha=0.6, label="loops (onboard poses)" if n == 0 else None)
    if result.accepted:
        q = [lp.query for lp in result.accepted]
        ax.plot(after[q, a], after[q, b], "o", color="tab:green", ms=4, label="loops (after)")
    ax.plot(after[0, a], after[0, b], "go")
    ax.set_xlabel(f"{'xyz'[a]} [m]")
    ax.set_ylabel(f"{'xyz'[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"flight {result.flight['flight_id']}: {len(result.accepted)} loops")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_of(result: OffboardResult, evaluation: Optional[dict] = None) -> dict:
    accepted = result.accepted
    out = {"flight_id": result.flight["flight_id"], "submaps": len(result.submaps), "keyframes": len(result.keyframes),
           "path_m": float(result.keyframes.path_length_m()[-1]), "candidates": len(result.loops),
           "loops_accepted": len(accepted), "loops_refined": sum(lp.refined for lp in accepted),
           "loop_weights_min": float(result.graph.loop_weights.min()) if len(result.graph.loop_weights) else None,
           "graph": {"error_before": result.graph.error_before, "error_after": result.graph.error_after,
                     "iterations": result.graph.iterations},
           "seconds": {k: round(v, 3) for k, v in result.seconds.items()},
           "skipped_submaps": [{"folder": f, "reason": r} for f, r in result.skipped]}
    if evaluation is not None:
        out["ground_truth"] = {k: v for k, v in evaluation.items() if k != "loops"}
    return out


def _markdown(summary: dict, evaluation: Optional[dict]) -> str:
    lines = [f"# Loop closure: flight {summary['flight_id']}", "",
             f"{summary['submaps']} submaps, {summary['keyframes']} keyframes, {summary['path_m']:.0f} m flown; "
             f"{summary['candidates']} candidates verified, {summary['loops_accepted']} loops accepted "
             f"({summary['loops_refined']} refined by registration into the match's submap).", "",
             "![trajectory](trajectory.png)", ""]
    lines += [f"Skipped (failed validation): {s['folder']}: {s['reason']}" for s in summary["skipped_submaps"]]
    lines += ["", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in summary["seconds"].items()]
    if evaluation is not None:
        g = summary["ground_truth"]
        recall = "n/a" if g["recall"] is None else f"{100 * g['recall']:.0f} %"
        lines += ["", "## Against the ground truth (evaluation only)", "",
                  "| figure | value |", "|---|---|",
                  f"| ATE RMSE before / after | {g['ate_before_m']:.3f} m / {g['ate_after_m']:.3f} m |",
                  f"| false loops accepted | {g['false_loops']} |",
                  f"| recall: revisits with an accepted loop | {g['revisits_with_loop']} / {g['revisits']} "
                  f"({recall}) |"]
        if g["refined_loops"]:
            lines.append(f"| relative-pose error of the {g['refined_loops']} refined loops, median: PnP prior -> "
                         f"refined | {g['refined_loops_median_pnp_m']:.3f} -> {g['refined_loops_median_final_m']:.3f} m, "
                         f"{g['refined_loops_median_pnp_deg']:.2f} -> {g['refined_loops_median_final_deg']:.2f} deg |")
    return "\n".join(lines) + "\n"


def write_outputs(result: OffboardResult, out_dir: str | Path, evaluation: Optional[dict] = None,
                  ground_truth_aligned: Optional[np.ndarray] = None) -> dict:
    """Write everything listed in the module docstring into ``out_dir``; returns the summary."""
    out = Path(out_dir)
    (out / "submaps").mkdir(parents=True, exist_ok=True)
    stamps = result.keyframes.stamps_ns
    write_tum(out / "trajectory.tum", stamps, result.poses_after)
    write_tum(out / "trajectory_onboard.tum", stamps, result.poses_before)
    write_kitti_poses(out / "trajectory.kitti", result.poses_after)
    write_kitti_times(out / "trajectory_times.txt", stamps)
    for m in result.submaps:
        replace_file(out / "submaps" / f"{submap_folder(m.submap_id)}.ply", ply_bytes(m.gaussians))
    rows = loop_rows(result)
    with open(out / "loops.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOOP_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    plot_loops(result, out / "trajectory.png", ground_truth_aligned)
    summary = summary_of(result, evaluation)
    if evaluation is not None:
        summary["ground_truth_loops"] = evaluation["loops"]
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "report.md").write_text(_markdown(summary, evaluation))
    return summary
