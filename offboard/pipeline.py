"""``lsg offboard run`` end to end: loop closure, pose graph and Gaussian adjustment (:mod:`offboard.run`), their
outputs (:mod:`offboard.outputs`), then structure refinement of every submap, the merged map and its report.

Evaluation (ground truth; held-out frames from the input log at poses from the onboard flight log) runs only after
every stage, and only when those files are given.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Optional

from onboard.config import RigConfig
from onboard.splat.ply import save_ply

from .loop_evaluation import evaluate_loops, ground_truth_in_estimate_frame
from .map_report import evaluate_refinement, refinement_markdown
from .outputs import write_outputs
from .refine.flight import merged_map, refine_submaps
from .run import OffboardResult, close_loops

Progress = Callable[[str], None]


def run_offboard(flight_dir: str | Path, out_dir: str | Path, overrides: list[str] | tuple[str, ...] = (),
                 progress: Progress = lambda _m: None, ground_truth=None, input_log=None, flight_log=None,
                 result: Optional[OffboardResult] = None) -> dict:
    """Every offboard stage on ``flight_dir``, outputs into ``out_dir``; returns the summary (``summary.json``).

    ground_truth: (stamps_ns, T_world_cam) of the flight, evaluated against after the pose graph; input_log and
    flight_log (both or neither): the input MCAP log and the onboard flight log, for held-out PSNR / SSIM;
    result: a loop closure already computed on this flight with these overrides (the benchmark's)."""
    out = Path(out_dir)
    result = result or close_loops(flight_dir, overrides, progress=progress)
    evaluation = gt_xyz = None
    if ground_truth is not None:
        evaluation, gt_xyz = evaluate_loops(result, ground_truth), ground_truth_in_estimate_frame(result, ground_truth)
    summary = write_outputs(result, out, evaluation, gt_xyz)
    cfg = result.cfg
    if not cfg.refine.enabled:
        return summary
    t = time.perf_counter()
    intrinsics = RigConfig(**result.flight["rig"]).calibration.intrinsics
    results = refine_submaps(flight_dir, result.submaps, out, intrinsics, cfg, progress)
    refine_s = time.perf_counter() - t
    merged = merged_map(results, result.submaps)
    save_ply(merged, out / "map.ply")
    progress(f"merged map: {len(merged)} Gaussians -> {out / 'map.ply'}")
    map_eval = None
    if input_log is not None and flight_log is not None:
        progress("evaluation: held-out frames before / after refinement")
        map_eval = evaluate_refinement(result.submaps, results, merged, input_log, flight_log, intrinsics, cfg,
                                       out / "renders.png")
    summary["refinement"] = {"submaps": results, "seconds": round(refine_s, 3), "merged_gaussians": len(merged),
                             "evaluation": map_eval}
    summary["seconds"]["refinement"] = round(refine_s, 3)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    with open(out / "report.md", "a") as f:
        f.write(refinement_markdown(results, map_eval, len(merged)))
    return summary
