"""ALIKED + LightGlue through onnxruntime: the exported models, their manifest, keypoints and matches."""
import json

import numpy as np
import pytest
from skimage import data

from onboard.config import FeatureConfig
from onboard.frontend.features import (REPO_MODELS, AlikedExtractor, Features, LightGlueMatcher, ModelMissingError,
                                       mutual_matches, normalize_keypoints)
from models.export_features import sha256


@pytest.fixture(scope="module")
def extractor():
    return AlikedExtractor(FeatureConfig(detect_scale=1.0))  # the network at full resolution


@pytest.fixture(scope="module")
def matcher():
    return LightGlueMatcher(FeatureConfig())


def _photo(h=480, w=640):
    import cv2

    return cv2.resize(data.astronaut(), (w, h), interpolation=cv2.INTER_AREA)


def test_manifest_matches_the_models_on_disk_and_records_agreement():
    manifest = json.loads((REPO_MODELS / "manifest.json").read_text())
    cfg = FeatureConfig()
    for name in (f"aliked-n16-k{cfg.max_keypoints}.onnx", f"lightglue-aliked-L{cfg.lightglue_layers}.onnx"):
        entry = manifest["models"][name]
        assert entry["sha256"] == sha256(REPO_MODELS / name)
        assert all(err < 1e-3 for err in entry["check"]["errors"].values())


def test_keypoints_are_in_the_image_with_unit_descriptors(extractor):
    f = extractor.extract(_photo())
    assert 400 <= len(f) <= 512
    assert f.keypoints.min() >= 0 and f.keypoints[:, 0].max() <= 639 and f.keypoints[:, 1].max() <= 479
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
    assert np.all((f.scores > 0) & (f.scores < 1))


def test_an_image_size_off_the_32_grid_is_padded_and_keypoints_stay_consistent(extractor):
    image = _photo()
    crop = image[5:475, 3:623]  # 620 x 470: padded inside the extractor
    full, part = extractor.extract(image), extractor.extract(crop)
    assert part.image_size == (620, 470)
    assert part.keypoints[:, 0].max() <= 619 and part.keypoints[:, 1].max() <= 469
    # most keypoints of the crop are found again in the full image at the offset position
    shifted = part.keypoints + np.array([3, 5], np.float32)
    d = np.linalg.norm(shifted[:, None] - full.keypoints[None], axis=2).min(axis=1)
    assert np.mean(d < 1.0) > 0.6


def test_detection_at_a_reduced_scale_gives_full_resolution_keypoints_and_descriptor_map(extractor):
    image = _photo()
    small = AlikedExtractor(FeatureConfig(detect_scale=0.75))
    full, part = extractor.extract(image, with_descriptor_map=True), small.extract(image, with_descriptor_map=True)
    assert part.image_size == (640, 480) and 400 <= len(part) <= 512
    assert part.keypoints.min() >= 0 and part.keypoints[:, 0].max() <= 639 and part.keypoints[:, 1].max() <= 479
    # the same corners are found at the same full-resolution pixels (a wrong scale or offset moves them by pixels)
    d = np.linalg.norm(part.keypoints[:, None] - full.keypoints[None], axis=2).min(axis=1)
    assert np.mean(d < 1.5) > 0.6 and np.median(d) < 1.0
    # the dense map is read at full-resolution points: it agrees with the full-scale map there
    pts = full.keypoints[:200]
    a, b = full.descriptor_map.sample(pts), part.descriptor_map.sample(pts)
    cosine = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    shifted = part.descriptor_map.sample(pts + 4.0)
    cosine_shifted = np.sum(a * shifted, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(shifted, axis=1))
    assert np.median(cosine) > 0.9 and np.median(cosine) > np.median(cosine_shifted) + 0.05


def test_lightglue_matches_a_translated_image_with_the_right_shift(extractor, matcher):
    image = _photo()
    shifted = np.roll(image, (9, -14), axis=(0, 1))
    a, b = extractor.extract(image), extractor.extract(shifted)
    m = matcher.match(a, b)
    assert len(m) > 250
    flow = b.keypoints[m.index1] - a.keypoints[m.index0]
    correct = np.linalg.norm(flow - np.array([-14, 9]), axis=1) < 1.5
    assert correct.mean() > 0.95
    assert np.all((m.scores > 0.1) & (m.scores <= 1.0))


def test_a_blank_image_and_an_empty_feature_set_give_no_matches_and_no_error(extractor, matcher):
    a = extractor.extract(_photo())
    blank = extractor.extract(np.zeros((480, 640), np.uint8))
    assert len(blank) < 100 and (len(blank) == 0 or blank.scores.max() < 0.05)  # only faint maxima of a flat map
    empty = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32), (640, 480))
    assert len(matcher.match(a, empty)) == 0 and len(matcher.match(empty, a)) == 0


def test_mutual_matches_keeps_mutual_best_pairs_over_the_threshold():
    p = np.full((4, 4), 1e-6)
    p[0, 1] = 0.9  # mutual
    p[1, 1] = 0.5  # loses column 1 to row 0
    p[2, 0] = 0.05  # mutual but under the threshold
    log = np.log(p)
    m = mutual_matches(log, 0.1)
    assert m.index0.tolist() == [0] and m.index1.tolist() == [1]
    np.testing.assert_allclose(m.scores, [0.9], rtol=1e-6)


def test_normalized_keypoints_span_the_longer_side():
    k = normalize_keypoints(np.array([[0, 0], [640, 480]], np.float32), 640, 480)
    np.testing.assert_allclose(k, [[-1, -0.75], [1, 0.75]])


def test_missing_model_names_the_file_and_the_fix(tmp_path):
    with pytest.raises(ModelMissingError, match="setup.sh"):
        AlikedExtractor(FeatureConfig(), models_dir=tmp_path)


def test_the_odometry_loads_models_from_the_configured_folder(tmp_path):
    from onboard.config import load_config
    from onboard.frontend.odometry import StereoOdometry

    from .conftest import REPO

    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", [f"features.models_dir={tmp_path}"])
    with pytest.raises(ModelMissingError, match=str(tmp_path)):
        StereoOdometry(cfg)
