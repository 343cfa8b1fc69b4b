"""The flight folder's submap format: a closed submap round-trips; each kind of damage is rejected naming the file."""
import io
import json
import shutil

import numpy as np
import pytest

from onboard.splat.ply import ply_bytes
from onboard.submap.format import (FlightFormatError, decode_image, read_submap, sha256, submap_files, write_submap)
from onboard.submap.keyframes import KeyframeDatabase, KeyframeDatabaseError

from .submap_fixtures import make_submap


def test_a_closed_submap_round_trips(tmp_path):
    submap = make_submap(3, keyframes=4)
    entry = write_submap(tmp_path, submap)
    assert entry["folder"] == "submap_0003" and entry["keyframes"] == 4 and entry["images"] == 4
    back = read_submap(tmp_path / "submap_0003")
    assert back.submap_id == 3 and back.length_m == submap.length_m
    g, h = submap.gaussians, back.gaussians
    for name in ("means", "log_scales", "logit_opacities", "keyframe_ids"):
        np.testing.assert_array_equal(getattr(h, name).detach().numpy(), getattr(g, name).detach().numpy())
    # colors go through the 3DGS layout's degree-0 SH coefficient: exact to float32 rounding
    np.testing.assert_allclose(h.colors.detach().numpy(), g.colors.detach().numpy(), rtol=0, atol=2e-7)
    for name in ("ids", "stamps_ns", "T_world_cam", "T_odometry", "edge_T", "edge_quality", "tracked", "offsets",
                 "keypoints", "descriptors", "points_cam", "global_descriptors"):
        np.testing.assert_array_equal(getattr(back.keyframes, name), getattr(submap.keyframes, name))
    assert back.images == submap.images
    assert decode_image(back.images[0]).shape == (48, 64, 3)
    manifest = json.loads((tmp_path / "submap_0003" / "manifest.json").read_text())
    assert manifest["counts"] == {"gaussians": 200, "keyframes": 4, "keypoints": int(submap.keyframes.offsets[-1]),
                                  "images": 4}
    assert manifest["anchor_T_world_cam"] == submap.keyframes.T_world_cam[0].tolist()
    assert manifest["time_span_ns"] == [0, 150_000_000]
    assert not list(tmp_path.glob(".*staging"))


def test_the_keyframe_database_splits_keypoints_per_keyframe():
    db = make_submap(0, keyframes=3).keyframes
    rows = [db.keypoints[db.keypoints_of(k)] for k in range(3)]
    assert sum(len(r) for r in rows) == len(db.keypoints) and db.global_descriptors.shape == (3, 0)


@pytest.fixture
def written(tmp_path):
    write_submap(tmp_path, make_submap(0))
    return tmp_path / "submap_0000"


def _rewrite(folder, name, data, fix_manifest=True):
    (folder / name).write_bytes(data)
    if fix_manifest:  # the damage is in the content, not a checksum mismatch
        m = json.loads((folder / "manifest.json").read_text())
        m["files"][name] = {"sha256": sha256(data), "bytes": len(data)}
        (folder / "manifest.json").write_text(json.dumps(m))


def test_a_truncated_ply_is_rejected_naming_it(written):
    data = (written / "gaussians.ply").read_bytes()
    _rewrite(written, "gaussians.ply", data[:-100])
    with pytest.raises(FlightFormatError, match=r"gaussians\.ply: truncated"):
        read_submap(written)


def test_a_wrong_checksum_is_rejected_naming_the_file(written):
    data = bytearray((written / "keyframes.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (written / "keyframes.npz").write_bytes(bytes(data))
    with pytest.raises(FlightFormatError, match=r"keyframes\.npz: sha256 does not match"):
        read_submap(written)


def test_a_missing_or_unknown_version_manifest_is_rejected(written):
    m = json.loads((written / "manifest.json").read_text())
    (written / "manifest.json").write_text(json.dumps({**m, "version": 99}))
    with pytest.raises(FlightFormatError, match=r"manifest\.json: unknown format version 99"):
        read_submap(written)
    (written / "manifest.json").unlink()
    with pytest.raises(FlightFormatError, match=r"manifest\.json: missing"):
        read_submap(written)


def test_nan_gaussians_are_rejected_naming_the_file(written):
    submap = make_submap(0)
    with np.errstate(invalid="ignore"):
        submap.gaussians.means.data[5, 1] = float("nan")
    _rewrite(written, "gaussians.ply", ply_bytes(submap.gaussians))
    with pytest.raises(FlightFormatError, match=r"gaussians\.ply: 1 vertices hold NaN"):
        read_submap(written)


def test_a_pickle_in_keyframes_npz_is_rejected(written):
    buffer = io.BytesIO()
    arrays = dict(np.load(written / "keyframes.npz"))
    arrays["ids"] = np.array([{"evil": 1}] * 3, dtype=object)
    np.savez(buffer, **arrays)
    _rewrite(written, "keyframes.npz", buffer.getvalue())
    with pytest.raises(FlightFormatError, match=r"keyframes\.npz: not a keyframe database .*pickle"):
        read_submap(written)


def test_keyframe_database_damage_is_described():
    db = make_submap(0).keyframes
    arrays = {k: v for k, v in np.load(io.BytesIO(db.to_bytes())).items()}
    arrays["offsets"] = arrays["offsets"][::-1].copy()
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with pytest.raises(KeyframeDatabaseError, match="offsets do not split"):
        KeyframeDatabase.from_bytes(buffer.getvalue())


def test_a_missing_listed_file_and_a_traversing_name_are_rejected(written, tmp_path):
    (written / "images" / "kf_000001.png").unlink()
    with pytest.raises(FlightFormatError, match=r"kf_000001\.png: missing"):
        read_submap(written)
    m = json.loads((written / "manifest.json").read_text())
    m["files"]["../../etc/passwd"] = {"sha256": "0", "bytes": 1}
    (written / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(FlightFormatError, match="bad file entry"):
        read_submap(written)


def test_writing_a_submap_id_twice_is_refused(written):
    with pytest.raises(FileExistsError):
        write_submap(written.parent, make_submap(0))
    shutil.rmtree(written)
    files = submap_files(make_submap(0), with_images=False)
    assert write_submap(written.parent, make_submap(0), files)["images"] == 0
