import numpy as np
import pytest

from onboard.geometry.se3 import se3_exp
from onboard.io.errors import DatasetError
from onboard.io.trajectory_files import (detect_format, load_trajectory, read_euroc_groundtruth, read_kitti_poses,
                                          read_tum, write_euroc_groundtruth, write_kitti_poses, write_tum)


def _poses(n=5):
    rng = np.random.default_rng(3)
    return np.array([se3_exp(rng.normal(size=6)) for _ in range(n)])


def test_tum_round_trip_keeps_nanosecond_stamps(tmp_path):
    stamps = np.array([1403715273262142976, 1403715273312143104, 1403715273362142976], dtype=np.int64)
    poses = _poses(3)
    write_tum(tmp_path / "t.txt", stamps, poses)
    s2, p2 = read_tum(tmp_path / "t.txt")
    np.testing.assert_array_equal(s2, stamps)
    np.testing.assert_allclose(p2, poses, atol=1e-8)
    assert detect_format(tmp_path / "t.txt") == "tum"


def test_kitti_and_euroc_round_trips(tmp_path):
    poses = _poses()
    write_kitti_poses(tmp_path / "k.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "k.txt"), poses, atol=1e-8)
    stamps = np.arange(5, dtype=np.int64) * 50_000_000 + 1403715273262142976
    write_euroc_groundtruth(tmp_path / "e.csv", stamps, poses)
    s2, p2 = read_euroc_groundtruth(tmp_path / "e.csv")
    np.testing.assert_array_equal(s2, stamps)
    np.testing.assert_allclose(p2, poses, atol=1e-8)
    assert detect_format(tmp_path / "k.txt") == "kitti" and detect_format(tmp_path / "e.csv") == "euroc"
    s3, _ = load_trajectory(tmp_path / "k.txt", rate_hz=10.0)
    np.testing.assert_array_equal(s3, np.arange(5) * 100_000_000)


def test_malformed_line_is_named(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("0 0 0 0 0 0 0 1\n1 0 0 zero 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"{p}:2: not a number"):
        read_tum(p)
    p.write_text("1 0 0 0 0 0 0 0 0 1 0 0\n1 0 0\n")
    with pytest.raises(DatasetError, match=rf"{p}:2: expected 12"):
        read_kitti_poses(p)


def test_unsorted_stamps_and_zero_quaternions_are_rejected_naming_the_line(tmp_path):
    import pytest

    from onboard.io.errors import DatasetError
    from onboard.io.trajectory_files import read_tum

    (tmp_path / "back.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n1.5 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="back.tum:3: time stamps must increase"):
        read_tum(tmp_path / "back.tum")
    (tmp_path / "zero.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0\n")
    with pytest.raises(DatasetError, match="zero.tum:2: zero quaternion"):
        read_tum(tmp_path / "zero.tum")
    (tmp_path / "huge.tum").write_text("1e30 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="huge.tum:1: bad time stamp"):
        read_tum(tmp_path / "huge.tum")
