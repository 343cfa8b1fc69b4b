"""EuRoC MAV ASL layout: ``mav0/cam0|cam1/{data.csv, data/*.png, sensor.yaml}`` and
``mav0/state_groundtruth_estimate0/data.csv``. Images are rectified with the calibration; the
ground truth (body = IMU frame) is brought to the rectified left camera through cam0's T_BS and
interpolated to the image stamps."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import yaml

from ..errors import InputError
from ..geometry.camera import PinholeIntrinsics
from ..geometry.rectify import RawCamera, StereoRectifier
from ..geometry.se3 import interpolate_poses, is_rigid
from .errors import DatasetError, read_text_file
from .frames import StereoFrame, StereoSequence
from .images import read_image, write_image
from .trajectory_files import read_euroc_groundtruth, write_euroc_groundtruth


def read_euroc_sensor(path: Path) -> tuple[RawCamera, np.ndarray]:
    """cam*/sensor.yaml -> (RawCamera, T_BS (4, 4) pose of the camera in the body frame)."""
    text = read_text_file(path)
    # The files start with OpenCV's '%YAML:1.0' directive, which is not valid YAML 1.1.
    text = "\n".join("" if ln.startswith("%YAML") else ln for ln in text.splitlines())
    try:
        y = yaml.safe_load(text)
        T_BS = np.array(y["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        fu, fv, cu, cv = (float(v) for v in y["intrinsics"])
        w, h = (int(v) for v in y["resolution"])
        dist = np.array(y["distortion_coefficients"], dtype=np.float64)
        model = y.get("distortion_model", "radial-tangential")
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(path, f"malformed sensor.yaml: {type(e).__name__}: {e}") from None
    if model != "radial-tangential":
        raise DatasetError(path, f"distortion model {str(model)[:40]!r} is not supported (radial-tangential only)")
    if not is_rigid(T_BS, tol=1e-4):
        raise DatasetError(path, "T_BS is not a rigid transform")
    if dist.shape not in ((4,), (5,)) or not np.isfinite(dist).all():
        raise DatasetError(path, f"distortion_coefficients: 4 or 5 finite numbers expected, got shape {dist.shape}")
    if not (np.isfinite([fu, fv, cu, cv]).all() and fu > 0 and fv > 0 and 0 < w <= 16384 and 0 < h <= 16384):
        raise DatasetError(path, "intrinsics and resolution must be finite and positive")
    return RawCamera(PinholeIntrinsics(fu, fv, cu, cv, w, h), dist), T_BS


def _read_image_list(path: Path) -> dict[int, tuple[str, int]]:
    """data.csv -> {stamp_ns: (file name, line number)}; malformed rows raise DatasetError."""
    text = read_text_file(path)
    out = {}
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        if len(parts) != 2 or not (parts[0].isascii() and parts[0].isdigit() and len(parts[0]) <= 19):
            raise DatasetError(path, f"expected 'timestamp_ns,filename', got {s[:60]!r}", line=no)
        if not parts[1] or "\x00" in parts[1] or "/" in parts[1] or "\\" in parts[1] or parts[1] in (".", ".."):
            raise DatasetError(path, f"bad image file name {parts[1][:60]!r}", line=no)
        out[int(parts[0])] = (parts[1], no)
    return out


def _mav0(root: Path) -> Path:
    for cand in (root / "mav0", root):
        if (cand / "cam0" / "data.csv").exists():
            return cand
    raise DatasetError(root, "not a EuRoC ASL folder (no mav0/cam0/data.csv)")


class EurocReader(StereoSequence):
    """Rectified stereo frames of a EuRoC sequence, with interpolated ground truth where it exists."""

    def __init__(self, root: str | Path):
        super().__init__()
        self.mav0 = _mav0(Path(root))
        cam0, T_B_c0 = read_euroc_sensor(self.mav0 / "cam0" / "sensor.yaml")
        cam1, T_B_c1 = read_euroc_sensor(self.mav0 / "cam1" / "sensor.yaml")
        self.channels = 1
        try:
            self.rectifier = StereoRectifier(cam0, cam1, np.linalg.inv(T_B_c0) @ T_B_c1)
        except (ValueError, cv2.error) as e:
            raise DatasetError(self.mav0 / "cam1" / "sensor.yaml", f"cannot rectify the pair: {e}") from None
        self.calibration = self.rectifier.calibration
        self.T_body_rect = T_B_c0 @ self.calibration.T_raw_rect
        left = _read_image_list(self.mav0 / "cam0" / "data.csv")
        right = _read_image_list(self.mav0 / "cam1" / "data.csv")
        for stamp in sorted(set(left) ^ set(right)):
            side, (name, no) = ("cam0", left[stamp]) if stamp in left else ("cam1", right[stamp])
            self.skipped.add(f"{self.mav0 / side / 'data.csv'}:{no}: stamp {stamp} ({name}) has no stereo partner")
        self._pairs = [(s, left[s][0], right[s][0]) for s in sorted(set(left) & set(right))]
        self.poses: dict[int, np.ndarray] = {}
        gt_path = self.mav0 / "state_groundtruth_estimate0" / "data.csv"
        if gt_path.exists():
            gt_stamps, T_W_B = read_euroc_groundtruth(gt_path)
            inside = [s for s, _, _ in self._pairs if gt_stamps[0] <= s <= gt_stamps[-1]]
            if inside:
                T = interpolate_poses(gt_stamps, T_W_B, np.array(inside, dtype=np.int64)) @ self.T_body_rect
                self.poses = dict(zip(inside, T))

    def __len__(self) -> int:
        return len(self._pairs)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i, (stamp, lname, rname) in enumerate(self._pairs):
            try:
                left = read_image(self.mav0 / "cam0" / "data" / lname, 1)
                right = read_image(self.mav0 / "cam1" / "data" / rname, 1)
            except DatasetError as e:
                self.skipped.add(str(e))
                continue
            size = (self.calibration.intrinsics.height, self.calibration.intrinsics.width)
            if left.shape != size or right.shape != size:
                self.skipped.add(f"{self.mav0 / 'cam0' / 'data' / lname}: image size {left.shape}/{right.shape}, "
                                 f"calibration says {size}")
                continue
            left, right = self.rectifier.rectify(left, right)
            yield StereoFrame(i, stamp, left, right, self.calibration, self.poses.get(stamp))


def _sensor_yaml(intr: PinholeIntrinsics, T_BS: np.ndarray, rate_hz: float) -> str:
    data = ", ".join(f"{float(x)!r}" for x in T_BS.ravel())
    return ("%YAML:1.0\nsensor_type: camera\ncomment: rectified by lsg-slam\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\nrate_hz: {rate_hz:g}\n"
            f"resolution: [{intr.width}, {intr.height}]\ncamera_model: pinhole\n"
            f"intrinsics: [{float(intr.fx)!r}, {float(intr.fy)!r}, {float(intr.cx)!r}, {float(intr.cy)!r}]\n"
            "distortion_model: radial-tangential\ndistortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n")


def write_euroc(frames: Sequence[StereoFrame] | Iterator[StereoFrame], out_root: str | Path) -> int:
    """Write rectified frames as a EuRoC ASL folder (``out_root/mav0``); returns the frame count.

    The images are already rectified, so the written calibration has zero distortion; the body
    frame is the left camera (cam0 T_BS = identity), and the ground truth, when every frame has
    it, is the left camera pose. RGB frames are written as they are (PNG keeps the color).
    """
    mav0 = Path(out_root) / "mav0"
    rows = {"cam0": [], "cam1": []}
    stamps, poses, calib = [], [], None
    for f in frames:
        if calib is None:
            calib = f.calibration
            for cam in rows:
                (mav0 / cam / "data").mkdir(parents=True, exist_ok=True)
        name = f"{f.stamp_ns}.png"
        write_image(mav0 / "cam0" / "data" / name, f.left)
        write_image(mav0 / "cam1" / "data" / name, f.right)
        for cam in rows:
            rows[cam].append(f"{f.stamp_ns},{name}")
        stamps.append(f.stamp_ns)
        poses.append(f.T_world_cam)
    if calib is None:
        raise InputError("no frames to write")
    rate = 1e9 / np.median(np.diff(stamps)) if len(stamps) > 1 else 10.0
    for cam, T_BS in (("cam0", np.eye(4)), ("cam1", calib.T_left_right)):
        (mav0 / cam / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(rows[cam]) + "\n")
        (mav0 / cam / "sensor.yaml").write_text(_sensor_yaml(calib.intrinsics, T_BS, rate))
    if all(p is not None for p in poses):
        (mav0 / "state_groundtruth_estimate0").mkdir(parents=True, exist_ok=True)
        write_euroc_groundtruth(mav0 / "state_groundtruth_estimate0" / "data.csv",
                                np.array(stamps, dtype=np.int64), np.array(poses))
    return len(stamps)
