"""``lsg offboard run`` on the small simulated loop flight: the loop is found and closed, the outputs are written,
nothing reads the ground truth, and a flight that fails validation is refused naming the file."""
import csv
import json
import shutil

import numpy as np
import pytest

from offboard.loop_evaluation import evaluate_loops
from offboard.run import close_loops
from onboard.io.trajectory_files import read_tum, write_tum
from onboard.splat.ply import load_ply
from tools.cli import main

OVERRIDES = ["loop.exclude_recent_s=5",  # the loop comes back to its start after 14 s
             "refine.iterations=10"]


@pytest.fixture(scope="module")
def closed(loop_flight, tmp_path_factory):
    flight_dir, info = loop_flight
    gt_file = tmp_path_factory.mktemp("gt") / "gt.tum"
    write_tum(gt_file, *info["ground_truth"])
    out = tmp_path_factory.mktemp("offboard")
    assert main(["offboard", "run", str(flight_dir), "--out", str(out / "with_gt"), "--ground-truth", str(gt_file),
                 *OVERRIDES]) == 0
    assert main(["offboard", "run", str(flight_dir), "--out", str(out / "without_gt"), *OVERRIDES]) == 0
    return out, info


def test_the_loop_is_closed_and_the_drift_taken_out(closed):
    out, _ = closed
    summary = json.loads((out / "with_gt" / "summary.json").read_text())
    g = summary["ground_truth"]
    assert summary["loops_accepted"] >= 1 and g["false_loops"] == 0
    assert g["ate_after_m"] < 0.4 * g["ate_before_m"]
    rows = list(csv.DictReader(open(out / "with_gt" / "loops.csv")))
    accepted = [r for r in rows if r["accepted"] == "True"]
    assert {(r["query"], r["match"]) for r in accepted} >= {("144", "0")}
    assert all(r["reason"] for r in rows if r["accepted"] == "False")  # every refusal says why
    assert (out / "with_gt" / "trajectory.png").stat().st_size > 10_000
    report = (out / "with_gt" / "report.md").read_text()
    assert "ATE RMSE before / after" in report and "## Structure refinement" in report


def test_outputs_hold_every_keyframe_and_submap_in_the_optimised_frame(closed, loop_flight):
    out, info = closed
    stamps, poses = read_tum(out / "without_gt" / "trajectory.tum")
    np.testing.assert_array_equal(stamps, info["ground_truth"][0])
    kitti = np.loadtxt(out / "without_gt" / "trajectory.kitti").reshape(-1, 3, 4)
    np.testing.assert_allclose(kitti, poses[:, :3, :], atol=1e-6)
    plys = sorted((out / "without_gt" / "submaps").glob("submap_*.ply"))
    assert len(plys) == 9
    assert all(len(load_ply(p)) > 1000 for p in plys)


def test_no_stage_reads_the_ground_truth(closed):
    out, _ = closed
    for name in ("trajectory.tum", "trajectory.kitti", "loops.csv"):
        assert (out / "with_gt" / name).read_bytes() == (out / "without_gt" / name).read_bytes(), name


def test_a_false_loop_is_refused_by_the_consistency_check(loop_flight):
    flight_dir, info = loop_flight
    # keyframe 10 said to be exactly where keyframe 2 was (about 35 m away along the loop)
    result = close_loops(flight_dir, OVERRIDES, injected=((10, 2, np.eye(4)),))
    injected = [lp for lp in result.loops if lp.refine_reason == "injected"]
    assert len(injected) == 1 and not injected[0].accepted
    assert injected[0].reason == "inconsistent with the other loops"
    assert evaluate_loops(result, info["ground_truth"])["false_loops"] == 0


def test_a_submap_that_fails_validation_is_skipped_and_reported_naming_the_file(loop_flight, tmp_path, capsys):
    flight_dir, _ = loop_flight
    broken = tmp_path / "flight"
    shutil.copytree(flight_dir, broken)
    npz = broken / "submap_0003" / "keyframes.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    assert main(["offboard", "run", str(broken), "--out", str(tmp_path / "out"), *OVERRIDES]) == 0
    assert "skipped submap_0003" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [s["folder"] for s in summary["skipped_submaps"]] == ["submap_0003"]
    assert "submap_0003/keyframes.npz" in summary["skipped_submaps"][0]["reason"]
    assert "sha256" in summary["skipped_submaps"][0]["reason"]
    assert "Skipped (failed validation): submap_0003" in (tmp_path / "out" / "report.md").read_text()
    refined = sorted(p.name for p in (tmp_path / "out" / "refined").glob("*.ply"))
    assert len(refined) == 8 and "submap_0003.ply" not in refined and (tmp_path / "out" / "map.ply").is_file()


def test_a_flight_whose_flight_json_fails_validation_is_refused_naming_the_file(loop_flight, tmp_path, capsys):
    flight_dir, _ = loop_flight
    broken = tmp_path / "flight"
    shutil.copytree(flight_dir, broken)
    (broken / "flight.json").write_text("{ not json")
    assert main(["offboard", "run", str(broken), "--out", str(tmp_path / "out")]) == 2
    assert "flight.json" in capsys.readouterr().err
