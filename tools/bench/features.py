"""Keypoints + matching per keyframe at 640x480, 2 threads: the ONNX models the front end runs, and
kornia's torch modules they were exported from, in the same run (the ratio holds on a noisy machine).

    python -m tools.bench.features
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from onboard.config import FeatureConfig, load_config
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from tools.bench.timing import median_p90_ms, print_stage_table
from tools.sim.simulator import StereoSimulator

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "models"))


def main() -> None:
    from export_features import AlikedTopK, LightGlueFixed

    torch.set_num_threads(2)
    fcfg = FeatureConfig(detect_scale=1.0)
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", ["sim.trajectory.start_s=12.0", "sim.trajectory.num_frames=10"])
    sim = StereoSimulator(cfg)
    a_img, b_img = sim.frame(0).left, sim.frame(6).left
    extractor, matcher = AlikedExtractor(fcfg), LightGlueMatcher(fcfg)
    a, b = extractor.extract(a_img), extractor.extract(b_img)
    rows = [
        (f"ALIKED-n16 top-{fcfg.max_keypoints}, onnxruntime, full resolution",
         median_p90_ms(lambda: extractor.extract(b_img), 10)),
        (f"LightGlue {fcfg.lightglue_layers} layers, {len(a)}x{len(b)}, onnxruntime",
         median_p90_ms(lambda: matcher.match(a, b), 10)),
        ("keypoints + matching per keyframe (sum of medians)", None),
    ]
    rows[2] = (rows[2][0], (rows[0][1][0] + rows[1][1][0], rows[0][1][1] + rows[1][1][1]))
    scaled = AlikedExtractor(FeatureConfig())  # the default features.detect_scale
    small = median_p90_ms(lambda: scaled.extract(b_img), 10)
    rows += [(f"ALIKED-n16 at features.detect_scale {scaled.cfg.detect_scale} (default)", small),
             ("the same + matching per keyframe (sum of medians)",
              (small[0] + rows[1][1][0], small[1] + rows[1][1][1]))]
    image = torch.from_numpy(np.repeat(b_img[None], 3, 0) / 255.0).float()[None]
    from kornia.feature import ALIKED

    aliked = AlikedTopK(fcfg.max_keypoints).net
    reference = ALIKED("aliked-n16", max_num_keypoints=fcfg.max_keypoints, detection_threshold=0.0)
    reference.load_state_dict(aliked.state_dict())
    reference.eval()
    lightglue = LightGlueFixed(9)
    from onboard.frontend.features import normalize_keypoints

    inputs = tuple(torch.from_numpy(x) for x in (normalize_keypoints(a.keypoints, 640, 480)[None],
                                                  normalize_keypoints(b.keypoints, 640, 480)[None],
                                                  a.descriptors[None], b.descriptors[None]))
    with torch.no_grad():
        rows += [
            ("kornia ALIKED-n16 (torch, reference)", median_p90_ms(lambda: reference(image), 5)),
            ("kornia LightGlue 9 layers (torch, reference)", median_p90_ms(lambda: lightglue(*inputs), 5)),
        ]
    print_stage_table(rows, "stage (640x480, 2 threads)", digits=0)


if __name__ == "__main__":
    main()
