"""offboard/map_report.py: the report's refinement section lists every submap (refined or skipped, with the reason)
and the held-out scores before, after and after on the pixels covered before, overall and per submap."""
from offboard.map_report import refinement_markdown


def _scores(psnr, ssim=0.7, coverage=0.8):
    return {"psnr": psnr, "ssim": ssim, "coverage": coverage, "views": 4}


def test_the_refinement_section_shows_each_submap_and_the_three_scores():
    results = [{"submap_id": 0, "status": "refined", "views": 12, "iterations": 500, "gaussians_before": 900,
                "keypoint_seeds": 25, "far_field": 40,
                "gaussians_after": 850, "loss_first": 0.2, "loss_last": 0.1, "seconds": 3.0},
               {"submap_id": 1, "status": "skipped", "reason": "submap_0001/manifest.json: sha256 mismatch"}]
    evaluation = {"held_out_views": 4, "per_submap": {0: {"before": _scores(20.0), "after": _scores(23.5),
                                                         "after_on_before_pixels": _scores(24.25)}},
                  "before": _scores(20.0), "after": _scores(23.5), "after_on_before_pixels": _scores(24.25),
                  "merged": _scores(None)}
    md = refinement_markdown(results, evaluation, 850)
    assert "| 0 | refined (12 keyframe images, 500 steps) | 900 (+25 from keypoints, +40 far field) -> 850 |" in md
    assert "skipped: submap_0001/manifest.json: sha256 mismatch" in md
    row = next(line for line in md.splitlines() if line.startswith("| all |"))
    assert "20.00" in row and "23.50" in row and "24.25" in row
    assert "same pixels" in md and "850 Gaussians" in md
    assert refinement_markdown(results, None, 850).count("| 0 |") == 1  # without the logs: no score table
