"""VLAD place recognition on ALIKED descriptors (faiss codebook and search)."""
import numpy as np
import pytest

from offboard.loops.place_recognition import fit_codebook, loop_candidates, vlad


def test_vlad_is_a_unit_vector_and_empty_descriptors_give_zeros():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 16)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    codebook = fit_codebook(d, 8)
    assert codebook.shape == (8, 16)
    v = vlad(d[:50], codebook)
    assert v.shape == (128,) and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    assert not vlad(np.zeros((0, 16), np.float32), codebook).any()
    with pytest.raises(ValueError, match="cannot fit a codebook"):
        fit_codebook(d[:4], 8)


def test_candidates_are_older_out_of_the_recent_window_and_from_other_submaps():
    g = np.eye(6, dtype=np.float32)
    g[5] = g[0]  # keyframe 5 looks exactly like keyframe 0
    stamps = np.arange(6, dtype=np.int64) * 10_000_000_000  # 10 s apart
    submaps = [{0}, {0, 1}, {1}, {1, 2}, {2}, {2}]
    found = loop_candidates(g, stamps, submaps, top_k=2, exclude_recent_s=25.0)
    assert found[0].query == 3 and found[0].match == 0  # 3 and 1 share submap 1; 2 is too recent
    best = [c for c in found if c.query == 5]
    assert best[0].match == 0 and best[0].score == pytest.approx(1.0)
    assert all(c.match < c.query and not submaps[c.match] & submaps[c.query] for c in found)
    assert all(stamps[c.query] - stamps[c.match] >= 25e9 for c in found)


def test_a_revisited_view_ranks_above_unrelated_ones(loop_flight):
    """On the small simulated loop flight, the keyframe back at the start finds the first keyframe first."""
    from offboard.flight_keyframes import FlightKeyframes
    from onboard.submap.format import validate_flight

    flight_dir, info = loop_flight
    kf = FlightKeyframes(validate_flight(flight_dir), info["cfg"].rig.calibration.intrinsics)
    descriptors = [kf.descriptors(i) for i in range(len(kf))]
    codebook = fit_codebook(np.concatenate(descriptors), 32)
    g = np.stack([vlad(d, codebook) for d in descriptors])
    revisit = 16  # frame 144: back at frame 0's place
    scores = g[:revisit - 3] @ g[revisit]  # every older keyframe outside its own and neighbouring submaps
    assert int(np.argmax(scores)) == 0
    assert scores[0] > np.sort(scores)[-2] + 0.05
