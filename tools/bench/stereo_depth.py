"""Stereo depth: accuracy on Middlebury (real, with ground truth) and speed at 640x480.

    python -m tools.bench.stereo_depth

Compares the project's SGBM backend (configs' defaults) with plain ``cv2.StereoSGBM_create``
(OpenCV's default parameters, only numDisparities raised to cover the scene) in the same run.
"""
from __future__ import annotations


import cv2
import numpy as np

from onboard.config import StereoConfig
from onboard.depth import SgbmStereo
from onboard.geometry.camera import PinholeIntrinsics, StereoCalibration
from tools.bench.middlebury import load_motorcycle, stereo_errors
from tools.bench.timing import median_p90_ms


def main() -> None:
    cv2.setNumThreads(2)
    left, right, gt = load_motorcycle()
    h, w = gt.shape
    calib = StereoCalibration(PinholeIntrinsics(1000.0, 1000.0, w / 2, h / 2, w, h), 0.1)
    ours = SgbmStereo(StereoConfig(num_disparities=64, max_depth_m=1e9), calib)
    plain = cv2.StereoSGBM_create(numDisparities=64)
    gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    rows = [("project SGBM (defaults, 64 disparities)", stereo_errors(ours.compute(left, right).disparity, gt)),
            ("plain cv2.StereoSGBM_create(numDisparities=64)",
             stereo_errors(plain.compute(gl, gr).astype(np.float32) / 16.0, gt))]
    print(f"Middlebury motorcycle {w}x{h} (scikit-image), {int(np.isfinite(gt).sum())} ground-truth pixels")
    print("| method | EPE [px] | bad-2px | density | EPE on valid | bad-2px on valid |")
    print("|---|---|---|---|---|---|")
    for name, e in rows:
        print(f"| {name} | {e['epe']:.2f} | {100 * e['bad2']:.1f} % | {100 * e['density']:.1f} % | "
              f"{e['epe_valid']:.2f} | {100 * e['bad2_valid']:.1f} % |")
    # Speed: a 640x480 pair (the motorcycle pair resized), the full compute() path.
    l6, r6 = cv2.resize(left, (640, 480)), cv2.resize(right, (640, 480))
    calib6 = StereoCalibration(PinholeIntrinsics(400.0, 400.0, 319.5, 239.5, 640, 480), 0.54)
    print("\n640x480 pair, 2 threads, median / p90 of 30 runs")
    print("| backend | disparities | ms (median) | ms (p90) |")
    print("|---|---|---|---|")
    for nd in (64, 128):
        s = SgbmStereo(StereoConfig(num_disparities=nd), calib6)
        med, p90 = median_p90_ms(lambda: s.compute(l6, r6))
        print(f"| project SGBM | {nd} | {med:.1f} | {p90:.1f} |")
    med, p90 = median_p90_ms(lambda: plain.compute(cv2.cvtColor(l6, cv2.COLOR_RGB2GRAY), cv2.cvtColor(r6, cv2.COLOR_RGB2GRAY)))
    print(f"| plain SGBM | 64 | {med:.1f} | {p90:.1f} |")


if __name__ == "__main__":
    main()
