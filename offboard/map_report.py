"""The refinement part of ``lsg offboard run``'s report: per-submap statistics, and with the flight's logs (evaluation
only) PSNR / SSIM on held-out frames before / after refinement and of the merged map, beside renders of a few of them
(``renders.png``: the real frame, before, after)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from onboard.config import Config  # noqa: E402
from onboard.geometry.camera import PinholeIntrinsics  # noqa: E402
from onboard.splat.gaussians import GaussianMap  # noqa: E402
from onboard.splat.ply import load_ply  # noqa: E402
from onboard.submap.format import Submap  # noqa: E402

from .map_evaluation import held_out_views, mean_scores, render_view, score_render, score_view, to_uint8  # noqa: E402

RENDERED_VIEWS = 4


def evaluate_refinement(submaps: list[Submap], results: list[dict], merged: GaussianMap, input_log, flight_log,
                        intrinsics: PinholeIntrinsics, cfg: Config, renders_png: Optional[Path] = None) -> dict:
    """Held-out PSNR / SSIM / coverage per refined submap (its adjusted map before, its refined map after, each on its
    render's silhouette; and after on the pixels covered before), overall (the mean over every held-out view) and of
    the merged map at the same views; ``renders_png``: a figure of a few of them."""
    refined = {r["submap_id"]: r for r in results if r["status"] == "refined"}
    spans = {m.submap_id: (m.keyframes.stamps_ns, m.keyframes.T_world_cam) for m in submaps if m.submap_id in refined}
    camera = intrinsics.scaled(cfg.refine.render_scale)
    views = held_out_views(spans, input_log, flight_log, camera, cfg.refine.holdout_stride,
                           cfg.refine.holdout_per_submap)
    by_id = {m.submap_id: m for m in submaps}
    per_submap, before_all, after_all, same_all, merged_all, shown = {}, [], [], [], [], []
    for sid in sorted(refined):
        mine = [v for v in views if v.submap_id == sid]
        after_map = load_ply(refined[sid]["out_ply"])
        before = [score_view(by_id[sid].gaussians, v) for v in mine]
        renders = [render_view(after_map, v) for v in mine]  # scored on its own silhouette and on the one before
        after = [(score_render(c, v, m), to_uint8(c)) for v, (c, m) in zip(mine, renders)]
        same = [score_render(c, v, b.mask) for v, (c, _), (b, _) in zip(mine, renders, before)]
        per_submap[sid] = {"before": mean_scores([s for s, _ in before]), "after": mean_scores([s for s, _ in after]),
                           "after_on_before_pixels": mean_scores(same)}
        before_all += [s for s, _ in before]
        after_all += [s for s, _ in after]
        same_all += same
        merged_all += [score_view(merged, v)[0] for v in mine]
        if mine:
            shown.append((sid, mine[len(mine) // 2], before[len(mine) // 2], after[len(mine) // 2]))
    if renders_png is not None and shown:
        step = max(1, len(shown) // RENDERED_VIEWS)
        plot_renders(shown[::step][:RENDERED_VIEWS], renders_png)
    return {"held_out_views": len(views), "per_submap": per_submap, "before": mean_scores(before_all),
            "after": mean_scores(after_all), "after_on_before_pixels": mean_scores(same_all),
            "merged": mean_scores(merged_all)}


def plot_renders(shown: list, path: Path) -> Path:
    """Rows of (real frame, before, after) for held-out views; ``shown``: (submap id, view, (score, render) before,
    (score, render) after)."""
    fig, axes = plt.subplots(len(shown), 3, figsize=(12, 3.2 * len(shown)), squeeze=False)
    for row, (sid, view, (sb, before), (sa, after)) in enumerate(shown):
        panels = [(view.image.numpy(), f"submap {sid}: held-out frame"),
                  (before, f"before refinement: {sb.psnr:.1f} dB"), (after, f"after: {sa.psnr:.1f} dB")]
        for ax, (img, title) in zip(axes[row], panels):
            ax.imshow(np.clip(img, 0, 255 if img.dtype == np.uint8 else 1))
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _fmt(scores: dict) -> str:
    if not scores or scores.get("psnr") is None:
        return "n/a"
    return f"{scores['psnr']:.2f} dB / {scores['ssim']:.3f} ({100 * scores['coverage']:.0f} % covered)"


def refinement_markdown(results: list[dict], evaluation: Optional[dict], merged_gaussians: int) -> str:
    """The report's refinement section."""
    lines = ["", "## Structure refinement", "",
             f"Merged map: `map.ply`, {merged_gaussians} Gaussians (3DGS PLY, optimised frame); refined submaps in "
             "`refined/`.", "", "| submap | status | Gaussians before -> after | loss first -> last | seconds |",
             "|---|---|---|---|---|"]
    for r in results:
        if r["status"] == "refined":
            lines.append(f"| {r['submap_id']} | refined ({r['views']} keyframe images, {r['iterations']} steps) | "
                         f"{r['gaussians_before']} (+{r['keypoint_seeds']} from keypoints, +{r['far_field']} far "
                         f"field) -> {r['gaussians_after']} | {r['loss_first']:.4f} -> {r['loss_last']:.4f} | {r['seconds']:.1f} |")
        else:
            lines.append(f"| {r['submap_id']} | skipped: {r['reason']} | | | |")
    if evaluation is not None:
        lines += ["", f"Held-out frames (not keyframes, from the input log; {evaluation['held_out_views']} views), PSNR "
                  "/ SSIM masked by the render's silhouette (and after on the pixels the map covered before):", "",
                  "| submap | before | after | after, same pixels as before |", "|---|---|---|---|"]
        for sid, s in evaluation["per_submap"].items():
            lines.append(f"| {sid} | {_fmt(s['before'])} | {_fmt(s['after'])} | {_fmt(s['after_on_before_pixels'])} |")
        lines += [f"| all | {_fmt(evaluation['before'])} | {_fmt(evaluation['after'])} | "
                  f"{_fmt(evaluation['after_on_before_pixels'])} |",
                  f"| merged map at the same views | | {_fmt(evaluation['merged'])} | |", "", "![renders](renders.png)"]
    return "\n".join(lines) + "\n"
