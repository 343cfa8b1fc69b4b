"""KITTI odometry layout: ``sequences/NN/{image_0,image_1 | image_2,image_3}/*.png``, ``calib.txt``,
``times.txt`` and ``poses/NN.txt`` (T_world_cam0, 3x4 row-major)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..errors import InputError
from ..geometry.camera import PinholeIntrinsics, StereoCalibration
from ..geometry.se3 import make_pose
from .errors import DatasetError, read_text_file
from .frames import StereoFrame, StereoSequence
from .images import read_image, write_image
from .trajectory_files import MAX_STAMP_NS, read_kitti_poses, read_kitti_times, write_kitti_poses, write_kitti_times


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt -> {"P0": (3, 4), ...}; a malformed line raises DatasetError naming the line."""
    text = read_text_file(path)
    out = {}
    for no, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        try:
            vals = [float(x) for x in rest.split()]
        except ValueError:
            raise DatasetError(path, f"not a number in line {line[:60]!r}", line=no) from None
        if not sep or len(vals) != 12 or not np.all(np.isfinite(vals)):
            raise DatasetError(path, f"expected 'KEY: 12 numbers', got {line[:60]!r}", line=no)
        out[key.strip()] = np.array(vals).reshape(3, 4)
    return out


def _sequence_dir(root: Path, sequence: str) -> tuple[Path, Path | None]:
    """Accept the dataset root (with sequences/ and poses/) or a sequence folder itself."""
    if (root / "sequences" / sequence).is_dir():
        seq = root / "sequences" / sequence
        poses = root / "poses" / f"{sequence}.txt"
    elif (root / "calib.txt").exists():
        seq = root
        poses = root.parent.parent / "poses" / f"{root.name}.txt"
    else:
        raise DatasetError(root, f"not a KITTI odometry folder (no sequences/{sequence}/ nor calib.txt)")
    return seq, poses if poses.exists() else None


def _stamp_offset_ns(seq_dir: Path) -> int:
    """This project's addition to the layout: stamp_offset_ns.txt holds the absolute stamp of
    times.txt's zero, so that MCAP -> KITTI -> MCAP keeps stamps. Absent in real KITTI: 0."""
    path = seq_dir / "stamp_offset_ns.txt"
    if not path.exists():
        return 0
    text = read_text_file(path).strip()
    if not (text.lstrip("-").isascii() and text.lstrip("-").isdigit() and len(text) <= 20
            and abs(int(text)) <= MAX_STAMP_NS):
        raise DatasetError(path, "expected one integer (nanoseconds)", line=1)
    return int(text)


class KittiReader(StereoSequence):
    """Stereo frames of one KITTI odometry sequence (already rectified by KITTI).

    ``color`` picks cameras 2/3 (RGB) instead of 0/1 (gray). Ground truth, when poses/NN.txt
    exists, is brought to the chosen left camera.
    """

    def __init__(self, root: str | Path, sequence: str = "00", color: bool = False):
        super().__init__()
        self.root = Path(root)
        self.seq_dir, poses_path = _sequence_dir(self.root, sequence)
        left_cam, right_cam = ("2", "3") if color else ("0", "1")
        self.channels = 3 if color else 1
        calib_path = self.seq_dir / "calib.txt"
        calib = read_kitti_calib(calib_path)
        for k in (f"P{left_cam}", f"P{right_cam}"):
            if k not in calib:
                raise DatasetError(calib_path, f"missing {k} line")
        P_l, P_r = calib[f"P{left_cam}"], calib[f"P{right_cam}"]
        if P_l[0, 0] <= 0:
            raise DatasetError(calib_path, "non-positive focal length")
        self.left_dir = self.seq_dir / f"image_{left_cam}"
        self.right_dir = self.seq_dir / f"image_{right_cam}"
        first = sorted(self.left_dir.glob("*.png"))
        if not first:
            raise DatasetError(self.left_dir, "no PNG images")
        h, w = read_image(first[0], self.channels).shape[:2]
        # P = K [I | t]: the camera center sits at -K^-1 P[:, 3] in the cam0 frame.
        K = P_l[:, :3]
        if not (K[1, 1] > 0 and np.isfinite(P_l).all() and np.isfinite(P_r).all()
                and abs(np.linalg.det(K)) > 1e-9):
            raise DatasetError(calib_path, f"P{left_cam} is not a camera matrix (focal lengths, finite values)")
        center_l = -np.linalg.solve(K, P_l[:, 3])
        center_r = -np.linalg.solve(K, P_r[:, 3])
        if not center_r[0] - center_l[0] > 1e-6:
            raise DatasetError(calib_path, f"P{right_cam} puts the right camera {center_r[0] - center_l[0]:.3g} m "
                                           f"right of the left one: the baseline must be positive")
        self.calibration = StereoCalibration(PinholeIntrinsics.from_K(K, w, h), float(center_r[0] - center_l[0]),
                                             T_raw_rect=make_pose(t=center_l))
        self.stamps_ns = read_kitti_times(self.seq_dir / "times.txt") + _stamp_offset_ns(self.seq_dir)
        self.poses = None
        if poses_path is not None:
            poses = read_kitti_poses(poses_path)
            if len(poses) != len(self.stamps_ns):
                raise DatasetError(poses_path, f"{len(poses)} poses for {len(self.stamps_ns)} times in times.txt")
            self.poses = poses @ self.calibration.T_raw_rect

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i, stamp in enumerate(self.stamps_ns):
            name = f"{i:06d}.png"
            try:
                left = read_image(self.left_dir / name, self.channels)
                right = read_image(self.right_dir / name, self.channels)
            except DatasetError as e:
                self.skipped.add(str(e))
                continue
            if left.shape != right.shape:
                self.skipped.add(f"{self.right_dir / name}: size {right.shape} differs from left {left.shape}")
                continue
            yield StereoFrame(i, int(stamp), left, right, self.calibration,
                              None if self.poses is None else self.poses[i])


def write_kitti(frames: Sequence[StereoFrame] | Iterator[StereoFrame], out_root: str | Path,
                sequence: str = "00") -> int:
    """Write frames as a KITTI odometry sequence under ``out_root``; returns the frame count.

    Gray frames go to image_0/1 with P0/P1, RGB ones to image_2/3 with P2/P3 (P0/P1 written too,
    so readers that expect them find them). Ground truth goes to poses/NN.txt when every frame has
    it. Frames are renumbered 000000.. in order.
    """
    out_root = Path(out_root)
    seq = out_root / "sequences" / sequence
    stamps, poses, n, calib, color = [], [], 0, None, None
    for f in frames:
        if calib is None:
            calib, color = f.calibration, f.left.ndim == 3
            dirs = ("image_2", "image_3") if color else ("image_0", "image_1")
            for d in dirs:
                (seq / d).mkdir(parents=True, exist_ok=True)
        write_image(seq / dirs[0] / f"{n:06d}.png", f.left)
        write_image(seq / dirs[1] / f"{n:06d}.png", f.right)
        stamps.append(f.stamp_ns)
        poses.append(f.T_world_cam)
        n += 1
    if calib is None:
        raise InputError("no frames to write")
    K = calib.intrinsics.K
    P_l = np.hstack([K, np.zeros((3, 1))])
    P_r = np.hstack([K, np.array([[-K[0, 0] * calib.baseline_m], [0.0], [0.0]])])
    lines = [f"P{i}: " + " ".join(f"{x:.12e}" for x in P.ravel())
             for i, P in enumerate((P_l, P_r, P_l, P_r))]
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    t0 = stamps[0]
    write_kitti_times(seq / "times.txt", np.array(stamps, dtype=np.int64) - t0)
    (seq / "stamp_offset_ns.txt").write_text(f"{t0}\n")
    if all(p is not None for p in poses):
        (out_root / "poses").mkdir(parents=True, exist_ok=True)
        write_kitti_poses(out_root / "poses" / f"{sequence}.txt", np.array(poses))
    return n
