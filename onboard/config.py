"""Typed, validated configuration loaded from the YAML files in ``configs/``.

A file may start with ``extends: other.yaml`` (a path relative to it): the other file is loaded
first and this one is merged over it, key by key. Command-line overrides ``key.sub=value`` are
merged last; their values are parsed as YAML scalars (``rig.fx=500``, ``sim.world=indoor``).
Any unknown key, wrong type or impossible value raises :class:`ConfigError` naming the key and
the file. Defaults are the paper's settings (LSG-SLAM, see DESIGN.md).
"""
from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .geometry.camera import PinholeIntrinsics, StereoCalibration
from .errors import InputError
from .geometry.se3 import is_rigid


class ConfigError(InputError):
    """A configuration file or override is malformed; the message names the key and the file."""


class _Section(BaseModel):
    # allow_inf_nan=False: .inf / .nan are refused for every number (focal lengths, rates, depth limits...)
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


# Camera -> body (FRD) for a forward-looking camera: body x (forward) = camera z,
# body y (right) = camera x, body z (down) = camera y.
FORWARD_CAMERA_T_BODY_CAM = [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


class RigConfig(_Section):
    """The rectified stereo rig: shared pinhole intrinsics of both images, baseline, extrinsic."""

    name: str = "rig"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    baseline_m: float = Field(gt=0, description="distance between the two camera centers")
    channels: Literal[1, 3] = 1
    rate_hz: float = Field(default=10.0, gt=0)
    T_body_cam: list[list[float]] = Field(
        default_factory=lambda: copy.deepcopy(FORWARD_CAMERA_T_BODY_CAM),
        description="4x4 pose of the left camera in the vehicle body frame (FRD)")

    @field_validator("T_body_cam")
    @classmethod
    def _rigid(cls, v: list[list[float]]) -> list[list[float]]:
        if not is_rigid(np.array(v, dtype=np.float64) if np.shape(v) == (4, 4) else np.zeros((3, 3)), tol=1e-4):
            raise ValueError("must be a 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1)")
        return v

    @property
    def calibration(self) -> StereoCalibration:
        return StereoCalibration(PinholeIntrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height),
                                 self.baseline_m)

    @property
    def T_body_cam_matrix(self) -> np.ndarray:
        return np.array(self.T_body_cam, dtype=np.float64)


class StereoConfig(_Section):
    """Dense stereo depth (see onboard/depth)."""

    backend: Literal["sgbm", "onnx"] = "sgbm"
    onnx_model: Optional[str] = Field(default=None, description="stereo network for the onnx backend")
    max_depth_m: float = Field(default=30.0, gt=0, description="depths beyond are invalid (paper: 30 m)")
    num_disparities: int = Field(default=128, gt=0, multiple_of=16)
    block_size: int = Field(default=5, ge=1)
    uniqueness_ratio: int = Field(default=10, ge=0, le=100, description="SGBM: best cost margin, percent")
    lr_max_diff: int = Field(default=1, ge=0, description="left-right consistency tolerance, pixels")
    speckle_window: int = Field(default=100, ge=0, description="speckle filter: largest blob removed, pixels")
    speckle_range: int = Field(default=2, ge=0, description="speckle filter: disparity variation in a blob")

    @field_validator("block_size")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError("must be odd")
        return v

    @model_validator(mode="after")
    def _onnx_needs_model(self) -> "StereoConfig":
        if self.backend == "onnx" and not self.onnx_model:
            raise ValueError("backend 'onnx' needs 'onnx_model' (path of the exported stereo network)")
        return self


class FeatureConfig(_Section):
    """ALIKED keypoints + LightGlue matching (ONNX models exported at set-up into models/)."""

    max_keypoints: int = Field(default=512, gt=0, description="paper: 512; names the model aliked-n16-k<N>.onnx")
    detect_scale: float = Field(default=0.625, ge=0.25, le=1.0,
                                description="ALIKED runs on the image resized by this factor (keypoints are given "
                                "in full-resolution pixels); 0.625 costs about half of 1.0 (the paper's) at the "
                                "same odometry accuracy on both simulated flights")
    min_score: float = Field(default=0.0, ge=0, lt=1,
                             description="keypoints scoring at most this are dropped (0: keep all K strongest maxima)")
    lightglue_layers: int = Field(default=3, ge=1, le=9,
                                  description="LightGlue layers run (of 9); names the model lightglue-aliked-L<N>.onnx")
    match_threshold: float = Field(default=0.1, gt=0, lt=1, description="LightGlue's filter_threshold")
    threads: int = Field(default=0, ge=0, description="onnxruntime threads; 0 = min(2, cores)")
    models_dir: Optional[str] = Field(default=None, description="folder of the exported .onnx models (relative to "
                                      "the config file); default: the repository's models/")


class PriorPoseConfig(_Section):
    """Prior pose of a frame against its keyframe: PnP + RANSAC, GICP when inliers are few."""

    reprojection_px: float = Field(default=2.0, gt=0, description="RANSAC inlier threshold")
    ransac_iterations: int = Field(default=200, gt=0)
    min_inliers: int = Field(default=30, ge=6, description="fewer PnP inliers -> GICP of the depth clouds")
    gicp_downsample_m: float = Field(default=0.1, gt=0, description="voxel size of the GICP clouds")
    gicp_max_correspondence_m: float = Field(default=0.5, gt=0)
    gicp_pixel_stride: int = Field(default=4, gt=0, description="depth pixels taken every N rows/columns")


class OdometryConfig(_Section):
    """Keyframe-based stereo odometry (onboard/frontend/odometry.py): frame-rate poses."""

    min_tracked: int = Field(default=120, ge=6, description="fewer keyframe points tracked -> new keyframe")
    min_tracked_ratio: float = Field(default=0.5, gt=0, le=1,
                                     description="tracked share of the keyframe's points under which a keyframe is made")
    max_translation_m: float = Field(default=1.0, gt=0, description="distance from the keyframe that makes a keyframe")
    max_rotation_deg: float = Field(default=10.0, gt=0, description="rotation from the keyframe that makes a keyframe")
    min_quality: float = Field(default=0.05, ge=0, le=1, description="a prior pose of lower quality is a loss")
    max_step_m: float = Field(default=3.0, gt=0, description="a jump larger than this per frame interval "
                              "(1 / rig.rate_hz; frames dropped upstream widen it) is a loss")
    max_point_depth_m: float = Field(default=30.0, gt=0, description="keyframe points farther away are not used")
    klt_window_px: int = Field(default=21, ge=5, le=63, description="KLT window side (pixels); smaller windows "
                               "follow a road's perspective change better, larger ones survive blur")
    tracker_min_points: int = Field(default=150, ge=0, description="with async_keyframes: fewer points tracked -> "
                                    "the frame path adds corners with a sparse stereo depth")
    tracker_new_corners: int = Field(default=150, ge=1, description="corners added at most each time")
    corner_spacing_px: int = Field(default=12, ge=1, description="least distance of a new corner from tracked points")
    max_untracked_s: float = Field(default=0.25, ge=0, description="with async_keyframes: frames that cannot be "
                                   "posed re-anchor the tracker at the constant-velocity guess and get no pose (not "
                                   "sent) for up to this long after the last pose; then tracking is lost (the pose "
                                   "goes out with quality -1, reset_counter counts it)")
    orb_tracking: bool = Field(default=True, description="with async_keyframes: where KLT keeps fewer than "
                               "tracker_min_points with a weak pose, track ORB keypoints frame to frame instead "
                               "(onboard/frontend/orb_matching.py) until a keyframe tracks well with KLT again")
    orb_features: int = Field(default=2500, ge=10, description="ORB keypoints detected per frame in that mode")
    orb_points: int = Field(default=1000, ge=10, description="points carried to the next frame in that mode (the "
                            "matched ones, then the strongest new keypoints with a stereo depth)")
    orb_radius_px: float = Field(default=40.0, gt=0, description="how far from its predicted position a point is "
                                 "matched in that mode")
    async_keyframes: bool = Field(default=True, description="build keyframes (ALIKED, depth, LightGlue) in a "
                                  "background thread while frames keep tracking the previous one: the frame path never "
                                  "waits (false: in the frame's call, for offline runs)")


class TrackingConfig(_Section):
    """Gaussian-splatting tracking of a mapping keyframe (paper eq. 4-7): Adam on its pose alone, the map frozen,
    L = L_render + alpha * L_warp; L_render = lambda_color * masked L1 color + lambda_depth * masked L1 depth (mask:
    silhouette > silhouette_threshold); L_warp = L_FP + gamma * L_FM over the LightGlue matches to the previous
    mapping keyframe."""

    iterations: int = Field(default=50, gt=0, description="at most this many Adam steps (early stop, lowest loss kept)")
    lambda_color: float = Field(default=1.0, ge=0)
    lambda_depth: float = Field(default=0.2, ge=0)
    gamma: float = Field(default=10.0, ge=0, description="weight of the descriptor term in L_warp")
    alpha: float = Field(default=10.0, ge=0, description="weight of L_warp")
    silhouette_threshold: float = Field(default=0.99, gt=0, lt=1)
    frame_interval: int = Field(default=2, gt=0, description="paper: 2 on KITTI, 5 on EuRoC")
    lr_rotation: float = Field(default=4e-4, gt=0, description="Adam learning rate of the rotation (rad)")
    lr_translation: float = Field(default=2e-3, gt=0, description="Adam learning rate of the translation (m)")
    render_loss: bool = Field(default=True, description="use L_render (off: warp loss alone, for the ablation)")
    warp_loss: bool = Field(default=True, description="use L_warp (off: render loss alone; in line, keyframe ATE "
                            "-78 % over the indoor flight's revisited room, +41 % along the urban road: "
                            "tools/bench/README.md)")
    max_keypoint_depth_m: float = Field(default=30.0, gt=0, description="keypoints farther away are masked out")
    warp_depth_agreement: float = Field(default=0.1, ge=0, description="keypoints whose rendered depth differs from "
                                        "their keyframe's stereo depth by more than this share are masked out (the "
                                        "map is blurred across depth edges, where keypoints lie); 0: off")
    warp_lift: Literal["stereo", "rendered"] = Field(default="stereo", description="L_warp lifts the previous "
                                                     "keyframe's keypoints with their own stereo depth or with the "
                                                     "map's rendered depth (the paper's; the map blurs depth at the "
                                                     "edges where keypoints lie: in line, keyframe ATE +38 / +13 % "
                                                     "against +25 / -1 % indoor / urban)")
    revisit_share: float = Field(default=0.5, ge=0, le=1, description="a mapping keyframe whose view the map holds "
                                 "for more than this share from an earlier pass over the same ground "
                                 "(onboard/tracking/revisit.py) is tracked by L_render alone (in line, keyframe ATE "
                                 "over the indoor flight's revisited room: tools/bench/README.md); 1: never")
    revisit_keyframes: int = Field(default=10, ge=1, description="Gaussians of an earlier pass: seeded by a mapping "
                                   "keyframe at least this many mapping keyframes back")
    revisit_path_ratio: float = Field(default=2.0, ge=1, description="and by one the drone has flown away from and "
                                      "back: the path since it longer than this times the straight distance to it")
    min_coverage: float = Field(default=0.2, ge=0, le=1, description="less of the view under the silhouette mask: "
                                "the map cannot track this keyframe (rejected)")
    patience: int = Field(default=8, ge=1, description="early stop after this many steps without a 0.1 % better loss")
    max_jump_m: float = Field(default=0.1, gt=0, description="a tracked pose farther than this from its start is "
                              "rejected (the odometry pose stands)")
    max_jump_deg: float = Field(default=2.0, gt=0, description="the same for the rotation")


class MappingConfig(_Section):
    """Gaussian mapping on the mapping keyframes (poses frozen; Adam on the Gaussians over a window of keyframes)."""

    iterations: int = Field(default=100, gt=0, description="optimization iterations per keyframe (paper 100)")
    window_overlap: int = Field(default=4, ge=0, description="window: the keyframes seeing most of the newest's points")
    window_random: int = Field(default=2, ge=0, description="window: random older keyframes added")
    lr_means: float = Field(default=1e-4, gt=0)
    lr_colors: float = Field(default=2.5e-3, gt=0)
    lr_opacity: float = Field(default=0.05, gt=0)
    lr_scales: float = Field(default=5e-3, gt=0, description="the original 3DGS's (the released code's 1e-3 leaves "
                             "the seeds as blurred as they start within 100 iterations)")
    ssim_weight: float = Field(default=0.2, ge=0, le=1, description="color loss: (1 - w) L1 + w (1 - SSIM)")
    color_weight: float = Field(default=0.5, ge=0, description="weight of the color loss beside the depth L1")
    seed_stride_px: int = Field(default=2, ge=1, description="seed a Gaussian every N rendered pixels")
    seed_radius_px: float = Field(default=2.0, gt=0, description="seed radius: this many render pixels' footprint "
                                  "(depth / focal each). 2 = one seeding cell at the default stride; the released "
                                  "code's one pixel leaves most of the view under the 0.99 silhouette tracking mask")
    seed_max_depth_m: float = Field(default=30.0, gt=0, description="stereo depths beyond are not seeded")
    seed_silhouette: float = Field(default=0.5, gt=0, le=1, description="seed where the rendered silhouette is lower")
    seed_depth_error: float = Field(default=0.1, gt=0, description="or where the rendered depth lies behind the "
                                    "stereo depth by more than this relative error")
    seed_coarse_ratio: float = Field(default=2.0, ge=0, description="and where the Gaussians covering a pixel are "
                                     "over this many times a new seed's size there (a surface mapped from afar, now "
                                     "seen closer: no densification onboard); the coarse ones on that surface are "
                                     "replaced. 0: off")
    seed_opacity: float = Field(default=0.5, gt=0, lt=1)
    prune_opacity: float = Field(default=0.005, gt=0, lt=1, description="Gaussians less opaque are removed")
    prune_scale_factor: float = Field(default=10.0, gt=1, description="Gaussians grown larger than this times their "
                                      "seed radius are removed")


class GaussianMapConfig(_Section):
    """The Gaussian map beside the odometry: which keyframes map, at what resolution, and how the live mapping
    process is run."""

    enabled: bool = Field(default=True, description="false: the keyframe odometry alone")
    keyframe_translation_m: float = Field(default=0.3, gt=0, description="a mapping keyframe after this distance "
                                          "from the last one")
    keyframe_rotation_deg: float = Field(default=10.0, gt=0, description="or after this rotation")
    render_scale: float = Field(default=0.5, gt=0, le=1, description="tracking and mapping render the image at "
                                "this scale (0.5: 320x240 from 640x480)")
    max_correction_m: float = Field(default=1.0, gt=0, description="a correction of the frame-rate poses larger "
                                    "than this is a re-initialisation (reset_counter + 1)")
    correct_odometry: bool = Field(default=True, description="the tracked mapping keyframes' poses correct the "
                                   "frame-rate poses sent (false: the map is still built and tracked on, the poses "
                                   "sent are the odometry's)")
    seed: int = Field(default=0, description="random choice of older window keyframes (offline runs are "
                      "deterministic for a seed)")
    live: bool = Field(default=True, description="the onboard process: tracking and mapping in their own OS process "
                       "at lower priority (false: in the frame's call, offline runs)")
    live_backlog: int = Field(default=4, ge=1, description="mapping keyframes waiting for the mapping process "
                              "(each up to 23 MB at 640x480); when full the oldest is only catalogued into the "
                              "keyframe database, not mapped (counted). Those that start with others waiting are "
                              "only seeded, so a backlog that a submap's writing or a burst of keyframes filled "
                              "empties within a few keyframes")
    live_nice: int = Field(default=19, ge=0, le=19, description="the mapping process's nice value (19: below the "
                           "odometry's keyframe thread, nice 10, which it would otherwise slow into resets on a few "
                           "cores)")
    live_threads: int = Field(default=1, ge=1, description="numba / torch / onnxruntime threads of the "
                              "mapping process")
    live_mapping_iterations: Optional[int] = Field(default=20, gt=0, description="mapping.iterations in the mapping "
                                                   "process (null: mapping.iterations); on a few CPU cores the "
                                                   "paper's 100 cannot keep up with a flight")
    live_tracking_iterations: Optional[int] = Field(default=20, gt=0, description="tracking.iterations there "
                                                    "(null: tracking.iterations)")
    live_time_budget: bool = Field(default=True, description="the mapping process fits each keyframe's tracking and "
                                   "mapping into the time until the next mapping keyframe is due (the mean interval "
                                   "of the last ones, shared among those waiting); live_mapping_iterations / "
                                   "live_tracking_iterations are then the most per keyframe (false: always that many)")
    live_budget_share: float = Field(default=0.8, gt=0, le=1, description="share of that interval the budget is (the "
                                     "rest: matching, seeding, pruning and the hand-over)")
    live_first_interval_s: float = Field(default=1.0, gt=0, description="the interval assumed until two mapping "
                                         "keyframes have come")
    live_tracking_share: float = Field(default=0.4, gt=0, lt=1, description="tracking stops at this share of the "
                                       "budget, mapping at its end")
    live_min_mapping_iterations: int = Field(default=1, ge=1, description="mapping iterations per keyframe however "
                                             "short its budget; when tracking does not fit beside them, the "
                                             "keyframe is mapped untracked (counted); none when another keyframe "
                                             "already waits as it starts: it is then only seeded (counted), and "
                                             "optimised in the windows of the keyframes after it")
    live_start_timeout_s: float = Field(default=120.0, gt=0, description="how long the mapping process may take to "
                                        "start (loading the models and compiling the renderer)")


class SubmapConfig(_Section):
    """Continuous submaps of the Gaussian map (the paper's): only the active one is kept in memory."""

    length_m: float = Field(default=150.0, gt=0, description="trajectory length that closes a submap (its memory "
                            "grows with the mapping keyframes in it)")


class StoreConfig(_Section):
    """The flight folder the closed submaps are written to, its disk budget, and their upload to the ground."""

    keyframe_images: bool = Field(default=True, description="keep each mapping keyframe's left image (for the "
                                  "offboard structure refinement)")
    image_format: Literal["png", "jpg"] = "png"
    jpeg_quality: int = Field(default=90, ge=1, le=100)
    max_disk_mb: float = Field(default=4096.0, gt=0, description="disk budget of the flight folder: then acknowledged "
                               "submaps are removed (oldest first), then images are dropped, then submaps")
    upload: bool = Field(default=True, description="announce closed submaps on Zenoh and serve their files")
    upload_max_mbps: float = Field(default=8.0, ge=0, description="upload bandwidth cap, megabits/s (0: none)")
    upload_chunk_kb: int = Field(default=256, ge=4, le=16384, description="file chunk per Zenoh query reply")
    upload_linger_s: float = Field(default=30.0, ge=0, description="at the end of the flight, when a ground station "
                                   "has been fetching, wait up to this long for it to acknowledge every submap")


class LoopConfig(_Section):
    """Offboard loop closure (``lsg offboard run``): place recognition on the keyframe databases, verification by
    LightGlue + PnP, registration of the query keyframe into the candidate's submap by render + warp loss."""

    codebook_size: int = Field(default=32, ge=2, description="VLAD clusters of ALIKED descriptors (fitted on the "
                               "flight's own keyframes)")
    codebook_samples: int = Field(default=50000, ge=100, description="descriptors sampled to fit the codebook")
    top_k: int = Field(default=5, gt=0, description="candidates per keyframe from place recognition")
    exclude_recent_s: float = Field(default=30.0, ge=0, description="candidates must be this much older than the "
                                    "query (and in another submap)")
    min_inliers: int = Field(default=100, gt=0, description="PnP + RANSAC inliers that accept a loop")
    max_drift_fraction: float = Field(default=0.1, gt=0, description="a loop's correction of the odometry larger than "
                                      "this share of the path flown between its keyframes (plus max_drift_floor_m) is "
                                      "rejected as implausible")
    max_drift_floor_m: float = Field(default=2.0, ge=0)
    consistency_drift_fraction: float = Field(default=0.05, gt=0, description="two loops are consistent when the "
                                              "cycle they close with the odometry errs at most this share of its "
                                              "two odometry legs (plus max_drift_floor_m): the legs are flown along "
                                              "the same places, so their drift mostly cancels")
    min_render_psnr_db: float = Field(default=19.0, ge=0, description="the match's submap rendered at the loop's "
                                      "PnP pose must reproduce the query keyframe's image to this PSNR (dB, where "
                                      "its silhouette > 0.99); 0: no render check")
    min_render_coverage: float = Field(default=0.1, gt=0, le=1, description="that mask's least share of the image")
    refine: bool = Field(default=True, description="refine the PnP prior by registering the query keyframe into the "
                         "candidate's submap (render + warp loss)")
    refine_iterations: int = Field(default=100, gt=0, description="Adam steps of the registration at most")
    refine_patience: int = Field(default=30, ge=1, description="its early stop: steps without a 0.1 % lower loss (the "
                                 "warp term's floor makes the loss fall slowly near the PnP prior)")
    render_scale: float = Field(default=0.5, gt=0, le=1, description="render scale of the registration")
    warp_points: Literal["stereo", "rendered"] = Field(default="stereo", description="the registration's warp "
                                                       "term lifts the match's keypoints with its stereo depth, or "
                                                       "with the submap's rendered depth (as onboard tracking)")
    sigma_translation_m: float = Field(default=0.05, gt=0, description="loop edge sigma at min_inliers inliers and "
                                       "1 px residual (scales with both)")
    sigma_rotation_deg: float = Field(default=0.1, gt=0)


class PoseGraphConfig(_Section):
    """The offboard pose graph (GTSAM): keyframe poses, odometry edges, loop edges under a robust kernel."""

    odometry_sigma_translation: float = Field(default=0.02, gt=0, description="odometry edge translation sigma per "
                                              "meter moved, at quality 1 (divided by the quality)")
    odometry_sigma_rotation_deg: float = Field(default=0.05, gt=0, description="rotation sigma per meter moved")
    odometry_sigma_floor_m: float = Field(default=0.01, gt=0, description="translation sigma of a short edge")
    odometry_sigma_floor_deg: float = Field(default=0.1, gt=0, description="rotation sigma of a short edge")
    broken_edge_sigma_m: float = Field(default=10.0, gt=0, description="an edge across a restarted pose chain "
                                       "(quality 0): barely constrains")
    broken_edge_sigma_deg: float = Field(default=30.0, gt=0)
    odometry_edges: Literal["odometry", "kept"] = Field(default="odometry", description="what an odometry edge "
                                                        "measures: the drone odometry's own motion between the two "
                                                        "keyframes (edge_T), or the difference of the poses they kept "
                                                        "(tracked on the map where they were)")
    robust_kernel: Literal["cauchy", "huber", "gnc", "none"] = Field(default="cauchy", description="the loop edges' "
                                                                      "robust cost (see offboard/pose_graph/graph.py)")
    kernel_width: float = Field(default=3.0, gt=0, description="cauchy / huber: the final width, in sigmas of the "
                                "loop's residual")
    gnc_inlier_probability: float = Field(default=0.99, gt=0, lt=1, description="gnc: a loop whose residual lies "
                                          "beyond this chi-square quantile is an outlier")
    max_iterations: int = Field(default=100, gt=0, description="Levenberg-Marquardt iterations")


class RefineConfig(_Section):
    """Offboard structure refinement of each submap (the paper's): spheres become ellipsoids, then every attribute is
    optimised against the submap's keyframe images (poses frozen, a random keyframe per step) with
    (1 - w) L1 + w (1 - SSIM) + scale_weight * mean(min(s1, s2, s3)) (the scale term after ``scale_warmup``)."""

    enabled: bool = Field(default=True, description="false: lsg offboard run stops after the Gaussian adjustment")
    iterations: int = Field(default=2000, gt=0, description="Adam steps per submap (the released code: 5000)")
    render_scale: float = Field(default=1.0, gt=0, le=1, description="the keyframe images are fitted at this "
                                "scale of their stored size")
    ssim_weight: float = Field(default=0.2, ge=0, le=1)
    scale_weight: float = Field(default=1.0, ge=0, description="weight of the smallest-axis regularisation "
                                "(mean over the Gaussians, meters); 0: ellipsoids without it")
    scale_warmup: int = Field(default=200, ge=0, description="iterations before the scale regularisation starts")
    anisotropic: bool = Field(default=True, description="false: the Gaussians stay spheres (the ablation's first "
                              "row)")
    max_scale_path_ratio: float = Field(default=0.25, ge=0, description="each Gaussian's scales are capped at this "
                                        "times its distance from the path the keyframes were flown along, so that "
                                        "none fills a view from between two keyframes (urban benchmark submaps: "
                                        "+0.5 dB held-out at 0.25, +0.24 at 0.5); 0: no cap")
    lr_means: float = Field(default=1e-4, gt=0)
    lr_colors: float = Field(default=2.5e-3, gt=0)
    lr_opacity: float = Field(default=0.05, gt=0)
    lr_scales: float = Field(default=2e-2, gt=0, description="log-scales (the released code: 6e-3; 2e-2 measured "
                             "+0.5 dB held-out on urban submaps at 2000 steps, +0.2 dB indoor)")
    lr_quats: float = Field(default=1e-3, gt=0)
    prune_every: int = Field(default=100, ge=0, description="cull Gaussians under prune_opacity every N steps (0: "
                             "never)")
    densify: bool = Field(default=False, description="the original 3DGS's clone / split of Gaussians with a large "
                          "view-space gradient (offboard/refine/densification.py)")
    densify_from: int = Field(default=200, ge=0, description="densify every densify_every steps from this step")
    densify_until: float = Field(default=0.6, gt=0, le=1, description="... until this share of the iterations")
    densify_every: int = Field(default=100, gt=0)
    densify_grad: float = Field(default=0.0002, gt=0, description="mean view-space gradient (NDC) that densifies")
    percent_dense: float = Field(default=0.01, gt=0, description="a Gaussian larger than this share of the scene "
                                 "extent is split, a smaller one cloned")
    densify_max_factor: float = Field(default=3.0, ge=1, description="at most this many times the Gaussians the "
                                      "submap started with (time per step grows with them)")
    prune_opacity: float = Field(default=0.005, gt=0, lt=1)
    keypoint_seeds: bool = Field(default=True, description="before refinement, seed spheres at each keyframe's "
                                 "keypoints (stereo depth) where the map leaves it uncovered: the keyframes the "
                                 "live mapping had no time for seeded nothing (offboard/refine/keypoint_seeds.py)")
    keypoint_seed_radius_px: float = Field(default=4.0, gt=0, description="their radius: this many pixels' "
                                           "footprint at their depth (at the refinement's scale)")
    keypoint_seed_max_depth_m: float = Field(default=30.0, gt=0, description="keypoints farther away seed nothing "
                                             "(the onboard seeding's limit; the far field covers the rest)")
    far_field: bool = Field(default=True, description="before refinement, seed spheres far out on the rays of each "
                            "keyframe's pixels the map leaves uncovered (sky, beyond the seeding's depth limit; "
                            "offboard/refine/far_field.py)")
    far_field_distance_m: float = Field(default=10000.0, gt=0, description="their distance from the camera")
    far_field_stride: int = Field(default=8, ge=1, description="one per cell of this many pixels (at the refinement's "
                                  "scale)")
    holdout_stride: int = Field(default=5, ge=1, description="evaluation: every Nth input frame that is not a keyframe "
                                "is a held-out view")
    holdout_per_submap: int = Field(default=8, ge=1, description="evaluation: held-out views per submap at most")


class OffboardConfig(_Section):
    """Where the per-submap work of ``lsg offboard run`` runs: a local process pool, or a Ray cluster."""

    executor: Literal["local", "ray"] = Field(default="local", description="local: a process pool on this computer "
                                              "(1 worker: in the calling process); ray: tasks on a Ray cluster")
    workers: int = Field(default=0, ge=0, description="local: processes (0: one per CPU core); ray: concurrent tasks "
                         "(0: the cluster's CPUs)")
    threads_per_task: int = Field(default=1, ge=1, description="numba / torch threads of each task (results are "
                                  "identical across executors for the same seed and threads); tasks run one at a "
                                  "time in the calling process take every core")
    ray_address: Optional[str] = Field(default=None, description="a running cluster (host:port, or 'auto'); null: "
                                       "start a local one")


class ZenohConfig(_Section):
    """Zenoh session of the onboard process and its tools. Multicast scouting is off by default:
    peers are named by ``connect`` / ``listen`` endpoints (e.g. ``tcp/127.0.0.1:7447``). ``tls``
    is passed through to Zenoh's ``transport/link/tls`` settings for real deployments. With
    ``shared_memory`` (on by default), large messages between two sessions on the same computer that both
    have it on (the camera driver and the onboard process) go through shared memory instead of the socket;
    a peer on another computer, or one with it off, gets them over the network as before. Zenoh's
    threads run at real-time priority ``realtime_priority`` where the process may (see
    ``onboard/runtime/realtime.py``)."""

    prefix: str = Field(default="drone", min_length=1, description="vehicle key prefix")
    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    scouting: bool = False
    tls: Optional[dict[str, Any]] = None
    shared_memory: bool = Field(default=True, description="Zenoh's shared-memory transport between processes on "
                                                          "this computer (transport/shared_memory/enabled)")
    realtime_priority: Optional[int] = Field(
        default=10, ge=1, le=99, description="SCHED_FIFO priority of the threads that move frames and poses (Zenoh's "
        "threads, the onboard process's pose output, the replay tool's put); null: normal scheduling "
        "(onboard/runtime/realtime.py)")

    @field_validator("prefix")
    @classmethod
    def _key(cls, v: str) -> str:
        if any(ch in v for ch in "*$?#") or v.startswith("/") or v.endswith("/"):
            raise ValueError("must be a plain key expression (no wildcards, no leading or trailing '/')")
        return v


class MavlinkConfig(_Section):
    """Poses to the autopilot (onboard/runtime/mavlink_out.py), MAVLink 2 through pymavlink."""

    connection: str = Field(default="udpout:127.0.0.1:14540",
                            description="pymavlink connection, e.g. udpout:127.0.0.1:14540, udpin:0.0.0.0:14550 "
                                        "or a serial device with its baud rate, /dev/ttyTHS1,921600")
    system_id: int = Field(default=1, ge=1, le=255, description="the vehicle's system id")
    component_id: int = Field(default=197, ge=1, le=255, description="197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY")
    vision_position_estimate: bool = Field(default=False, description="also send VISION_POSITION_ESTIMATE (older "
                                                                      "autopilots)")
    heartbeat_hz: float = Field(default=1.0, gt=0)
    position_sigma_m: float = Field(default=0.02, gt=0, description="position standard deviation at quality 1")
    rotation_sigma_deg: float = Field(default=0.5, gt=0, description="attitude standard deviation at quality 1")
    max_age_ms: float = Field(default=300.0, gt=0, description="a pose older than this (image time -> ready to send) "
                              "is not sent: ArduPilot's EKF takes external navigation at most 500 ms old and PX4's "
                              "EKF2_EV_DELAY goes up to 300 ms; a late pose would be fused as if it were fresh")
    velocity_window_s: float = Field(default=0.4, ge=0, description="velocity: a fit over the poses of this window "
                                     "(quadratic; 0: the difference of the last two poses)")
    velocity_sigma_mps: float = Field(default=0.08, ge=0, description="the velocity fit's own error in agile flight "
                                      "(its lag), added in quadrature to what its residuals say (python -m "
                                      "tools.bench.autopilot: 0.085 m/s RMS on the main job's flight)")
    attitude_from_autopilot: bool = Field(default=True, description="tilt the local FRD frame by the autopilot's "
                                          "ATTITUDE on the same link (at start and at re-initialisations); without "
                                          "one the vehicle is taken as level at the first pose")
    set_origin: Optional[list[float]] = Field(default=None, description="[latitude deg, longitude deg, altitude m]: "
                                              "set the EKF origin (SET_GPS_GLOBAL_ORIGIN) at the autopilot's first "
                                              "HEARTBEAT")

    @field_validator("set_origin")
    @classmethod
    def _origin(cls, v: Optional[list[float]]) -> Optional[list[float]]:
        if v is not None and (len(v) != 3 or not -90 <= v[0] <= 90 or not -180 <= v[1] <= 180
                              or not all(np.isfinite(v))):
            raise ValueError("must be [latitude -90..90, longitude -180..180, altitude m]")
        return v


class ViewerConfig(_Section):
    """A live view in Foxglove (onboard/runtime/live_view.py), off the frame path."""

    foxglove: bool = Field(default=False, description="serve a Foxglove WebSocket from the onboard process")
    host: str = Field(default="127.0.0.1", description="where it listens (0.0.0.0: every interface)")
    port: int = Field(default=8765, ge=0, le=65535, description="0: any free port")
    hz: float = Field(default=10.0, gt=0, le=100, description="pose and status updates per second")
    image_hz: float = Field(default=2.0, gt=0, le=30, description="left images per second")
    image_scale: float = Field(default=0.5, gt=0, le=1, description="the image's size sent")
    trajectory_poses: int = Field(default=2000, ge=2, description="poses kept in /slam/trajectory")


class RuntimeConfig(_Section):
    """The onboard process (onboard/runtime/process.py)."""

    queue_frames: int = Field(default=4, ge=1, description="input queue; when full the oldest frame is dropped")
    status_hz: float = Field(default=1.0, gt=0, description="status on Zenoh and in the flight log")
    stale_after_s: float = Field(default=2.0, gt=0, description="no frame for this long: status says so")
    gil_switch_interval_ms: float = Field(default=0.5, gt=0, description="sys.setswitchinterval of the process "
                                          "(Python's default 5 ms delays the receiving thread)")
    estimator_priority: Optional[int] = Field(
        default=5, ge=1, le=99, description="SCHED_FIFO priority of the estimator thread (the frame-rate tracker; "
        "below zenoh.realtime_priority so that frames and poses still move first): another program on the "
        "companion computer cannot take its core; the keyframe work stays at normal priority, niced. null: normal")
    max_restarts: int = Field(default=3, ge=0, description="times a dead estimator thread is restarted before the "
                              "process reports failed and `lsg onboard` exits non-zero (for its supervisor to restart)")


class TrajectorySourceConfig(_Section):
    """Where the simulated flight goes: a trajectory file, or a procedural path."""

    kind: Literal["file", "loop", "survey"] = "loop"
    path: Optional[str] = Field(default=None, description="trajectory file, relative to the config file")
    format: Optional[Literal["kitti", "euroc", "tum"]] = None
    times_path: Optional[str] = Field(default=None, description="KITTI format: times file (else rig.rate_hz)")
    T_traj_cam: Optional[list[list[float]]] = Field(
        default=None, description="4x4 pose of the left camera in the trajectory's body frame (EuRoC: T_BS)")
    start_s: float = Field(default=0.0, ge=0)
    num_frames: int = Field(default=300, gt=0)
    camera_height_m: float = Field(default=1.65, gt=0, description="KITTI-format files: camera above ground")
    speed_mps: float = Field(default=5.0, gt=0, description="procedural paths")
    size_m: float = Field(default=60.0, gt=0, description="procedural paths: loop diameter / survey side")
    altitude_m: float = Field(default=1.65, gt=0, description="procedural paths: camera above ground")

    @field_validator("T_traj_cam")
    @classmethod
    def _rigid(cls, v):
        return None if v is None else RigConfig._rigid(v)

    @model_validator(mode="after")
    def _file_needs_path(self) -> "TrajectorySourceConfig":
        if self.kind == "file" and (self.path is None or self.format is None):
            raise ValueError("kind 'file' needs both 'path' and 'format'")
        return self


class SensorEffectsConfig(_Section):
    noise_sigma: float = Field(default=1.0, ge=0, description="gaussian pixel noise, in 8-bit gray levels")
    exposure_variation: float = Field(default=0.0, ge=0, lt=1, description="relative amplitude of gain drift")
    motion_blur_samples: int = Field(default=1, ge=1, description="sub-frame renders averaged (1 = off)")
    exposure_time_s: float = Field(default=0.01, ge=0)


class SimConfig(_Section):
    world: Literal["urban", "indoor"] = "urban"
    seed: int = 0
    trajectory: TrajectorySourceConfig = TrajectorySourceConfig()
    sensor: SensorEffectsConfig = SensorEffectsConfig()
    image_format: Literal["png", "raw"] = "png"


class Config(_Section):
    """The whole configuration. ``source`` is the file it was loaded from (None if built in code)."""

    rig: RigConfig
    stereo: StereoConfig = StereoConfig()
    features: FeatureConfig = FeatureConfig()
    prior_pose: PriorPoseConfig = PriorPoseConfig()
    odometry: OdometryConfig = OdometryConfig()
    tracking: TrackingConfig = TrackingConfig()
    mapping: MappingConfig = MappingConfig()
    gs: GaussianMapConfig = GaussianMapConfig()
    submap: SubmapConfig = SubmapConfig()
    store: StoreConfig = StoreConfig()
    loop: LoopConfig = LoopConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    refine: RefineConfig = RefineConfig()
    offboard: OffboardConfig = OffboardConfig()
    zenoh: ZenohConfig = ZenohConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    viewer: ViewerConfig = ViewerConfig()
    sim: Optional[SimConfig] = None
    source: Optional[str] = None

    def resolve_path(self, p: str) -> Path:
        """A path from the config, relative to the folder of the file it was loaded from."""
        path = Path(p)
        if path.is_absolute() or self.source is None:
            return path
        return (Path(self.source).parent / path).resolve()


_EXPONENT_NUMBER = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")


def _numbers(node: Any) -> Any:
    """``node`` with every string written as an exponent number (``1e9``, ``-2E-3``: YAML 1.1 reads them as strings
    without a dot) made a float, as a user typing a number means one."""
    if isinstance(node, dict):
        return {k: _numbers(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_numbers(v) for v in node]
    if isinstance(node, str) and _EXPONENT_NUMBER.match(node):
        return float(node.replace("_", ""))
    return node


MAX_CONFIG_VALUES = 100_000  # values in a config once YAML aliases are expanded (a real one holds ~300)


def _expanded_size(node: Any, memo: dict[int, int]) -> int:
    """How many values ``node`` holds with every alias expanded (counted once per shared object: no expansion)."""
    if not isinstance(node, (dict, list)):
        return 1
    if id(node) not in memo:
        memo[id(node)] = MAX_CONFIG_VALUES + 1  # a cycle (a recursive alias) counts as too large
        children = node.values() if isinstance(node, dict) else node
        memo[id(node)] = 1 + sum(_expanded_size(c, memo) for c in children)
    return memo[id(node)]


MAX_CONFIG_NESTING = 64  # flow brackets deep ([ or {); a real config nests 4


def _flow_depth(text: str) -> int:
    """The deepest nesting of YAML flow brackets outside quotes and comments (checked before parsing: PyYAML
    takes seconds, then recurses out of the stack, on thousands of nested brackets)."""
    depth = deepest = 0
    quote = None
    for line in text.splitlines():
        for c in line:
            if quote:
                quote = None if c == quote else quote
            elif c in "'\"":
                quote = c
            elif c == "#":
                break
            elif c in "[{":
                depth += 1
                deepest = max(deepest, depth)
            elif c in "]}":
                depth = max(depth - 1, 0)
        if quote == "'":
            quote = None
    return deepest


def _yaml(text: str) -> Any:
    """YAML through ``yaml.safe_load`` (plain data only), exponent numbers made floats; ConfigError-free: raises
    yaml.YAMLError, or ValueError for a document nested too deeply or holding more than MAX_CONFIG_VALUES values
    (an alias bomb)."""
    if _flow_depth(text) > MAX_CONFIG_NESTING:
        raise ValueError("nested too deeply")
    try:
        data = yaml.safe_load(text)
        if _expanded_size(data, {}) > MAX_CONFIG_VALUES:
            raise ValueError(f"more than {MAX_CONFIG_VALUES} values once its aliases are expanded")
        return _numbers(data)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, ValueError) as e:  # missing, not UTF-8, a NUL in the name
        raise ConfigError(f"{path}: cannot read config file: {getattr(e, 'strerror', None) or e}") from None
    try:
        data = _yaml(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where}: invalid YAML: {getattr(e, 'problem', e)}") from None
    except ValueError as e:
        raise ConfigError(f"{path}: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _load_tree(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: 'extends' cycle: {' -> '.join(map(str, seen + (path,)))}")
    data = _read_yaml(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends: must be a file name")
    return _merge(_load_tree(path.parent / parent, seen + (path,)), data)


def parse_override(text: str) -> dict[str, Any]:
    """``"a.b.c=value"`` -> ``{"a": {"b": {"c": value}}}`` with value parsed as a YAML scalar."""
    key, sep, raw = text.partition("=")
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r}: expected key.sub=value")
    try:
        value = _yaml(raw) if raw.strip() else None
    except (yaml.YAMLError, ValueError) as e:
        why = "value is not valid YAML" if isinstance(e, yaml.YAMLError) else f"value {e}"
        raise ConfigError(f"override {text[:80]!r}: {why}") from None
    tree: dict[str, Any] = {}
    node = tree
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return tree


def with_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """A config tree with ``key.sub=value`` overrides merged in (the input is not changed)."""
    for o in overrides:
        data = _merge(data, parse_override(o))
    return data


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    """Validate a nested dict into a :class:`Config`; errors name the key and ``source``."""
    try:
        return Config.model_validate({**data, "source": None if source == "<dict>" else source})
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    except ValidationError as e:
        lines = []
        for err in e.errors():
            key = ".".join(str(p) for p in err["loc"]) or "<top level>"
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            lines.append(f"{source}: {key}: {msg}")
        raise ConfigError("\n".join(lines)) from None


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load, merge (``extends``, then overrides) and validate a YAML config file."""
    path = Path(path)
    data = with_overrides(_load_tree(path), overrides)
    if "source" in data:
        raise ConfigError(f"{path}: source: unknown key")
    return config_from_dict(data, str(path.resolve()))
