"""Loop closure against ground truth (evaluation only: nothing here feeds back into :mod:`offboard.run`).

- ATE of the keyframe trajectory before (the onboard poses) and after the pose graph (SE(3)-aligned, evo);
- per accepted loop: its relative pose's error against the ground truth's, for the PnP prior and the constraint
  (refined where registration was accepted); a loop whose constraint is off by more than ``FALSE_LOOP_M`` or
  ``FALSE_LOOP_DEG`` is a false loop;
- recall: of the keyframes that revisit a place (an older keyframe of another submap, at least the loop's recent
  window older, within ``revisit_m`` and ``revisit_deg`` in the ground truth), the share with an accepted loop.
"""

from __future__ import annotations

import numpy as np

from onboard.geometry.se3 import interpolate_poses, inverse, rotation_angle_deg

from .evaluation.trajectory_metrics import associate_and_align, ate
from .run import OffboardResult
from onboard.errors import InputError

FALSE_LOOP_M = 1.0
FALSE_LOOP_DEG = 5.0


def _error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = inverse(T_true) @ T_est
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d[:3, :3])


def evaluate_loops(result: OffboardResult, ground_truth: tuple[np.ndarray, np.ndarray], revisit_m: float = 5.0,
                   revisit_deg: float = 30.0) -> dict:
    """ground_truth: (stamps_ns (N,), T_world_cam (N, 4, 4)) of the left camera; the figures above as a dict."""
    kf = result.keyframes
    stamps = kf.stamps_ns
    gt_stamps, gt_poses = ground_truth
    inside = (stamps >= gt_stamps[0]) & (stamps <= gt_stamps[-1])
    if inside.sum() < 3:
        raise InputError(f"only {int(inside.sum())} keyframes lie inside the ground truth's time span")
    gt = interpolate_poses(gt_stamps, gt_poses, stamps[inside])
    gt_all = np.full((len(kf), 4, 4), np.nan)
    gt_all[inside] = gt
    out = {"keyframes": len(kf), "keyframes_with_ground_truth": int(inside.sum())}
    for name, poses in (("before", result.poses_before), ("after", result.poses_after)):
        assoc = associate_and_align((stamps[inside], poses[inside]), (stamps[inside], gt), align="se3",
                                    max_diff_s=1e-6)
        out[f"ate_{name}_m"] = ate(assoc)["rmse"]
    loops = []
    for lp in result.accepted:
        if not (inside[lp.query] and inside[lp.match]):
            continue
        T_true = inverse(gt_all[lp.match]) @ gt_all[lp.query]
        pnp = _error(lp.T_pnp, T_true)
        final = _error(lp.T_match_query, T_true)
        loops.append({"query": kf.nodes[lp.query].keyframe_id, "match": kf.nodes[lp.match].keyframe_id,
                      "pnp_m": pnp[0], "pnp_deg": pnp[1], "final_m": final[0], "final_deg": final[1],
                      "refined": lp.refined, "false": final[0] > FALSE_LOOP_M or final[1] > FALSE_LOOP_DEG})
    out["loops"] = loops
    out["false_loops"] = int(sum(lp["false"] for lp in loops))
    refined = [lp for lp in loops if lp["refined"]]
    for key in ("pnp_m", "final_m", "pnp_deg", "final_deg"):
        out[f"refined_loops_median_{key}"] = float(np.median([lp[key] for lp in refined])) if refined else None
    out["refined_loops"] = len(refined)
    # recall over the keyframes that revisit a place
    p = gt_all[:, :3, 3]
    window_ns = result.cfg.loop.exclude_recent_s * 1e9
    with_loop = {lp.query for lp in result.accepted}
    revisits = found = 0
    for q in np.nonzero(inside)[0]:
        older = np.nonzero(inside & (stamps <= stamps[q] - window_ns))[0]
        older = [j for j in older if not set(kf.nodes[j].submaps) & set(kf.nodes[q].submaps)]
        if not older:
            continue
        d = np.linalg.norm(p[older] - p[q], axis=1)
        near = [j for j, dj in zip(older, d) if dj <= revisit_m and
                rotation_angle_deg(gt_all[j][:3, :3].T @ gt_all[q][:3, :3]) <= revisit_deg]
        if near:
            revisits += 1
            found += int(q in with_loop)
    out["revisits"] = revisits
    out["revisits_with_loop"] = found
    out["recall"] = found / revisits if revisits else None
    return out


def ground_truth_in_estimate_frame(result: OffboardResult, ground_truth: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(K, 3) the ground-truth positions at the keyframes (inside its time span), SE(3)-aligned onto the optimised
    trajectory (for plotting beside it)."""
    stamps = result.keyframes.stamps_ns
    inside = (stamps >= ground_truth[0][0]) & (stamps <= ground_truth[0][-1])
    gt = interpolate_poses(*ground_truth, stamps[inside])
    assoc = associate_and_align((stamps[inside], gt), (stamps[inside], result.poses_after[inside]), align="se3",
                                max_diff_s=1e-6)
    return np.asarray(assoc.est.positions_xyz)
