"""The loop constraint on two renders of a known Gaussian map: LightGlue + PnP, then registration of the query into
the match's submap (render + warp loss), against the true relative pose."""
import numpy as np
import pytest
import torch

from offboard.flight_keyframes import FlightKeyframes
from offboard.loops.place_recognition import Candidate
from offboard.loops.verification import LoopVerifier
from onboard.config import FeatureConfig, load_config
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from onboard.geometry.camera import PinholeIntrinsics
from onboard.geometry.se3 import inverse, rotation_angle_deg
from onboard.splat import render
from onboard.submap.format import Submap, encode_image
from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry

from .conftest import REPO
from .gs_scene import pose, textured_scene

CAMERA = PinholeIntrinsics(240.0, 240.0, 159.5, 119.5, 320, 240)


def _keyframe(scene, T, index, extractor):
    with torch.no_grad():
        out = render(scene, CAMERA, T)
    sil = out.silhouette.numpy()
    depth = np.where(sil > 0.5, out.depth.numpy() / np.maximum(sil, 1e-6), 0.0)
    image = (np.clip(out.color.numpy(), 0, 1) * 255).round().astype(np.uint8)
    f = extractor.extract(image)
    uv = np.round(f.keypoints).astype(int)
    d = depth[uv[:, 1], uv[:, 0]]
    rows = np.nonzero(d > 0)[0]
    points = CAMERA.unproject(f.keypoints[rows].astype(np.float64), d[rows])
    entry = KeyframeEntry(index, index * 10**9, T, T, np.eye(4), 0.0, True, f.keypoints[rows].astype(np.float32),
                          f.descriptors[rows].astype(np.float16), points.astype(np.float32))
    return entry, encode_image(image)


@pytest.fixture(scope="module")
def two_views():
    scene = textured_scene(spacing=0.03)
    scene.keyframe_ids[:] = 0
    extractor = AlikedExtractor(FeatureConfig())
    T_match, T_query = pose(), pose(tx=0.25, ty=-0.1, tz=0.3, ry=4.0, rx=-2.0)
    match, image_match = _keyframe(scene, T_match, 0, extractor)
    query, image_query = _keyframe(scene, T_query, 1, extractor)
    submaps = [Submap(0, scene, KeyframeDatabase.from_entries([match]), {0: image_match}),
               Submap(1, scene.select(torch.zeros(len(scene), dtype=torch.bool)),
                      KeyframeDatabase.from_entries([query]), {1: image_query})]
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", ["loop.render_scale=1.0"])
    kf = FlightKeyframes(submaps, CAMERA, segment_starts=(0, 1))
    return kf, cfg, extractor, inverse(T_match) @ T_query


def _error(T, T_true):
    d = inverse(T_true) @ T
    return np.linalg.norm(d[:3, 3]), rotation_angle_deg(d[:3, :3])


def test_pnp_prior_and_registration_recover_the_relative_pose(two_views):
    kf, cfg, extractor, T_true = two_views
    verifier = LoopVerifier(kf, cfg, LightGlueMatcher(cfg.features), extractor)
    loop = verifier.verify(Candidate(1, 0, 0.9))
    assert loop.accepted, loop.reason
    assert loop.inliers >= 100
    assert loop.render_psnr_db >= cfg.loop.min_render_psnr_db and loop.render_coverage > 0.5
    t_pnp, r_pnp = _error(loop.T_pnp, T_true)
    assert t_pnp < 0.02 and r_pnp < 0.6
    verifier.constrain(loop)
    assert loop.refined, loop.refine_reason
    t_ref, r_ref = _error(loop.T_match_query, T_true)
    assert t_ref < 0.02 and r_ref < 0.5
    assert t_ref <= t_pnp * 1.05 and r_ref <= r_pnp * 1.05  # the map's dense term does not pull it off
    assert loop.sigmas.shape == (6,) and np.all(loop.sigmas > 0) and loop.rms_px < 1.0


def test_a_loop_with_too_few_inliers_is_refused_with_the_reason(two_views):
    kf, cfg, extractor, _ = two_views
    strict = cfg.model_copy(update={"loop": cfg.loop.model_copy(update={"min_inliers": 10_000})})
    loop = LoopVerifier(kf, strict, LightGlueMatcher(cfg.features), extractor).verify(Candidate(1, 0, 0.9))
    assert not loop.accepted and "inliers < 10000" in loop.reason


def test_a_correction_the_path_cannot_explain_is_refused(two_views):
    kf, cfg, extractor, _ = two_views
    moved = FlightKeyframes(list(kf.submaps.values()), CAMERA, segment_starts=(0, 1))
    moved.nodes[1].T_world_cam = moved.nodes[1].T_world_cam.copy()
    moved.nodes[1].T_world_cam[:3, 3] += [30.0, 0, 0]  # the onboard poses put the query 30 m away
    loop = LoopVerifier(moved, cfg, LightGlueMatcher(cfg.features), extractor).verify(Candidate(1, 0, 0.9))
    assert not loop.accepted and "the path flown can explain" in loop.reason


def _with_match_gaussians(kf, gaussians):
    """The two views' keyframes with the match's submap holding ``gaussians`` (its keyframe database unchanged)."""
    match = kf.submaps[0]
    return FlightKeyframes([Submap(0, gaussians, match.keyframes, match.images), kf.submaps[1]], CAMERA,
                           segment_starts=(0, 1))


def test_a_place_alike_only_in_its_features_is_refused_by_the_render_check(two_views):
    kf, cfg, extractor, _ = two_views
    # the same keypoints and 3D points (a repeated texture matches as well as the place itself), but the match's
    # submap holds another look: its Gaussians' colors shuffled
    gaussians = kf.submaps[0].gaussians
    shuffled = gaussians.select(torch.ones(len(gaussians), dtype=torch.bool))
    with torch.no_grad():
        shuffled.colors.copy_(shuffled.colors[torch.randperm(len(shuffled), generator=torch.Generator().manual_seed(0))])
    other = _with_match_gaussians(kf, shuffled)
    loop = LoopVerifier(other, cfg, LightGlueMatcher(cfg.features), extractor).verify(Candidate(1, 0, 0.9))
    assert loop.inliers >= 100 and not loop.accepted
    assert loop.render_psnr_db < cfg.loop.min_render_psnr_db
    assert "rendered at the loop pose" in loop.reason and "dB against the query image" in loop.reason
    unchecked = cfg.model_copy(update={"loop": cfg.loop.model_copy(update={"min_render_psnr_db": 0.0})})
    assert LoopVerifier(other, unchecked, LightGlueMatcher(cfg.features), extractor).verify(Candidate(1, 0, 0.9)).accepted


def test_a_match_submap_that_does_not_cover_the_query_view_is_refused(two_views):
    kf, cfg, extractor, _ = two_views
    gaussians = kf.submaps[0].gaussians
    other = _with_match_gaussians(kf, gaussians.select(torch.zeros(len(gaussians), dtype=torch.bool)))
    loop = LoopVerifier(other, cfg, LightGlueMatcher(cfg.features), extractor).verify(Candidate(1, 0, 0.9))
    assert not loop.accepted and loop.render_coverage == 0.0
    assert "covers 0% of the query's view" in loop.reason
