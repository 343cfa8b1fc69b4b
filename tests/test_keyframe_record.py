"""The keyframe record: its bytes round-trip, and bytes that are not a record are refused with a clear error."""
import io

import numpy as np
import pytest

from onboard.frontend.features import DescriptorMap, Features
from onboard.frontend.keyframe_record import KeyframeRecord, KeyframeRecordError


def _record(with_map=True) -> KeyframeRecord:
    rng = np.random.default_rng(0)
    dmap = DescriptorMap(tuple(rng.normal(size=(1, 4, s, s)).astype(np.float32) for s in (8, 4, 2, 2)), (1, 2),
                         (8, 8), 0.5) if with_map else None
    f = Features(rng.uniform(0, 6, (5, 2)).astype(np.float32), rng.uniform(0, 1, 5).astype(np.float32),
                 rng.normal(size=(5, 16)).astype(np.float32), (8, 6), dmap)
    return KeyframeRecord(7, 123_456_789, 2, np.eye(4), rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                          rng.uniform(0, 5, (6, 8)).astype(np.float32), f, rng.normal(size=(5, 3)))


@pytest.mark.parametrize("with_map", [True, False])
def test_a_record_survives_its_bytes(with_map):
    r = _record(with_map)
    back = KeyframeRecord.from_bytes(r.to_bytes())
    assert (back.index, back.stamp_ns, back.reset_counter) == (7, 123_456_789, 2)
    for name in ("T_world_cam", "image", "depth", "points_cam"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    for name in ("keypoints", "scores", "descriptors"):
        np.testing.assert_array_equal(getattr(back.features, name), getattr(r.features, name))
    assert back.features.image_size == (8, 6)
    if with_map:
        m, n = back.features.descriptor_map, r.features.descriptor_map
        assert (m.offset, m.padded_size, m.scale) == (n.offset, n.padded_size, n.scale)
        for a, b in zip(m.components, n.components):
            np.testing.assert_array_equal(a, b)
    else:
        assert back.features.descriptor_map is None


def test_truncated_garbage_and_inconsistent_records_are_refused():
    data = _record().to_bytes()
    for bad in (data[: len(data) // 2], b"", b"not an archive at all"):
        with pytest.raises(KeyframeRecordError, match="not a keyframe record"):
            KeyframeRecord.from_bytes(bad)
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.zeros(5, np.int64), T_world_cam=np.eye(4), image=np.zeros((4, 4), np.uint8),
             depth=np.zeros((3, 3), np.float32), keypoints=np.zeros((0, 2)), scores=np.zeros(0),
             descriptors=np.zeros((0, 8)), points_cam=np.zeros((0, 3)))
    with pytest.raises(KeyframeRecordError, match="depth is not float32 of the image's size"):
        KeyframeRecord.from_bytes(buffer.getvalue())
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.zeros(5, np.int64))
    with pytest.raises(KeyframeRecordError, match="lacks"):
        KeyframeRecord.from_bytes(buffer.getvalue())


def test_an_object_array_is_refused_not_unpickled():
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(KeyframeRecordError):
        KeyframeRecord.from_bytes(buffer.getvalue())
