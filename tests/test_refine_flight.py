"""offboard/refine/flight.py and offboard/executor.py: per-submap refinement tasks on the local pool and on a local
Ray cluster give identical maps for the same seed; the merged PLY holds every submap's Gaussians in the optimised
frame and reads in plyfile with the 3DGS property names; a submap that fails validation is skipped and reported."""
import os
import secrets
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from offboard.outputs import write_outputs
from offboard.refine.flight import merge_maps, merged_map, refine_submaps
from offboard.run import close_loops, flight_config
from onboard.splat.ply import FLOAT_FIELDS, load_ply, save_ply
from onboard.submap.format import submap_folder

OVERRIDES = ["loop.exclude_recent_s=5", "refine.iterations=8"]
SUBMAPS = 3  # refined here: the first three of the loop flight's nine


@pytest.fixture(scope="module")
def closed(loop_flight, tmp_path_factory):
    flight_dir, _ = loop_flight
    result = close_loops(flight_dir, OVERRIDES)
    out = tmp_path_factory.mktemp("refine")
    write_outputs(result, out)
    return flight_dir, result, out


def _refine(closed, out: Path, *overrides: str):
    flight_dir, result, adjusted = closed
    if out != adjusted:
        shutil.copytree(adjusted / "submaps", out / "submaps")
    cfg = flight_config(result.flight, [*OVERRIDES, *(f"offboard.{o}" for o in overrides)])
    return refine_submaps(flight_dir, result.submaps[:SUBMAPS], out, result.keyframes.intrinsics, cfg)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray cluster (one head node, 2 CPUs, Ray's token authentication) started for these tests, stopped
    after."""
    port = _free_port()
    ray = str(Path(sys.executable).with_name("ray"))
    before = os.environ.get("RAY_AUTH_TOKEN")
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)  # the cluster's and this client's
    started = subprocess.run([ray, "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                              "--disable-usage-stats"], capture_output=True, text=True, timeout=120)
    assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
    yield f"127.0.0.1:{port}"
    subprocess.run([ray, "stop", "--force"], capture_output=True, timeout=120)
    if before is None:
        del os.environ["RAY_AUTH_TOKEN"]
    else:
        os.environ["RAY_AUTH_TOKEN"] = before


def test_the_local_pool_and_a_ray_cluster_give_identical_maps(closed, tmp_path, ray_cluster):
    pool = _refine(closed, tmp_path / "pool", "workers=2")
    on_ray = _refine(closed, tmp_path / "ray", "executor=ray", f"ray_address={ray_cluster}", "workers=2")
    assert [r["status"] for r in pool] == ["refined"] * SUBMAPS == [r["status"] for r in on_ray]
    for a, b in zip(pool, on_ray):
        assert a["submap_id"] == b["submap_id"] and Path(a["out_ply"]).parent.name == "refined"
        assert Path(a["out_ply"]).read_bytes() == Path(b["out_ply"]).read_bytes(), a["name"]
        assert not load_ply(a["out_ply"]).isotropic


def test_the_merged_map_holds_every_submap_in_the_optimised_frame(closed, tmp_path):
    flight_dir, result, adjusted = closed
    results = _refine(closed, tmp_path, "workers=1")
    merged = merged_map(results, result.submaps)
    parts = [load_ply(r["out_ply"]) for r in results] + [m.gaussians for m in result.submaps[SUBMAPS:]]
    assert len(merged) == sum(len(p) for p in parts)
    np.testing.assert_allclose(merged.means.detach().numpy(),
                               np.concatenate([p.means.detach().numpy() for p in parts]))
    # the adjusted submaps are in the optimised frame: their means are the merged map's (unrefined part)
    tail = sum(len(p) for p in parts[:SUBMAPS])
    adjusted_means = np.concatenate([load_ply(adjusted / "submaps" / f"{submap_folder(m.submap_id)}.ply")
                                     .means.detach().numpy() for m in result.submaps[SUBMAPS:]])
    np.testing.assert_allclose(merged.means.detach().numpy()[tail:], adjusted_means, atol=1e-5)
    path = tmp_path / "map.ply"
    save_ply(merged, path)
    back = load_ply(path)
    np.testing.assert_array_equal(back.means.detach().numpy(), merged.means.detach().numpy())
    np.testing.assert_array_equal(back.keyframe_ids.numpy(), merged.keyframe_ids.numpy())
    vertex = PlyData.read(str(path))["vertex"]  # another reader, the 3DGS names
    assert vertex.count == len(merged) and set(FLOAT_FIELDS) <= set(vertex.data.dtype.names)
    assert len(merge_maps([])) == 0


def test_a_submap_that_fails_validation_is_skipped_and_the_others_refined(closed, tmp_path):
    flight_dir, result, adjusted = closed
    broken = tmp_path / "flight"
    shutil.copytree(flight_dir, broken)
    image = sorted((broken / "submap_0001" / "images").iterdir())[0]
    data = bytearray(image.read_bytes())
    data[len(data) // 2] ^= 0xFF
    image.write_bytes(bytes(data))
    (tmp_path / "out").mkdir()
    shutil.copytree(adjusted / "submaps", tmp_path / "out" / "submaps")
    results = refine_submaps(broken, result.submaps[:SUBMAPS], tmp_path / "out", result.keyframes.intrinsics,
                             result.cfg)
    assert [r["status"] for r in results] == ["refined", "skipped", "refined"]
    assert "submap_0001" in results[1]["reason"] and "sha256" in results[1]["reason"]
    assert not (tmp_path / "out" / "refined" / "submap_0001.ply").exists()
