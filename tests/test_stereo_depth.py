import cv2
import numpy as np
import pytest

from onboard.config import StereoConfig
from onboard.depth import SgbmStereo, make_stereo_depth
from onboard.depth.onnx_stereo import OnnxStereo
from tools.bench.middlebury import fill_from_left, load_motorcycle, stereo_errors
from tools.sim.simulator import StereoSimulator

from .conftest import small_sim_config


@pytest.fixture(scope="module")
def sim_frame():
    # Indoor flight at 320x240 so that 64 disparities reach 0.6 m.
    cfg = small_sim_config("sim_indoor", 4, ("rig.width=320", "rig.height=240", "rig.cx=159.5", "rig.cy=119.5",
                                             "rig.fx=190.0", "rig.fy=190.0", "sim.sensor.noise_sigma=1.0"))
    return StereoSimulator(cfg).frame(2)


def test_sgbm_depth_matches_simulator_ground_truth(sim_frame):
    f = sim_frame
    r = SgbmStereo(StereoConfig(num_disparities=64), f.calibration).compute(f.left, f.right)
    assert r.depth.dtype == np.float32 and r.depth.shape == f.left.shape
    assert np.all(r.depth[~r.valid] == 0) and np.all(r.depth[r.valid] > 0)
    ok = r.valid & (f.depth > 0)
    assert ok.mean() > 0.6
    rel = np.abs(r.depth[ok] - f.depth[ok]) / f.depth[ok]
    assert np.median(rel) < 0.03
    assert np.mean(rel < 0.1) > 0.85


def test_depth_limit_invalidates_far_pixels(sim_frame):
    f = sim_frame
    r = SgbmStereo(StereoConfig(num_disparities=64, max_depth_m=3.0), f.calibration).compute(f.left, f.right)
    assert r.valid.any() and r.depth.max() <= 3.0
    assert not r.valid[f.depth > 3.5].mean() > 0.05


def test_beats_plain_opencv_sgbm_on_middlebury():
    left, right, gt = load_motorcycle()
    from onboard.geometry.camera import PinholeIntrinsics, StereoCalibration

    calib = StereoCalibration(PinholeIntrinsics(1000.0, 1000.0, 370.0, 250.0, 741, 500), 0.1)
    ours = stereo_errors(SgbmStereo(StereoConfig(num_disparities=64, max_depth_m=1e9), calib)
                         .compute(left, right).disparity, gt)
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right)]
    plain = stereo_errors(cv2.StereoSGBM_create(numDisparities=64).compute(*gray).astype(np.float32) / 16, gt)
    assert ours["epe"] < plain["epe"] and ours["bad2"] < plain["bad2"]
    assert ours["epe_valid"] < 1.3 and ours["density"] > 0.8


def test_fill_from_left():
    d = np.array([[0.0, 2.0, 0.0, 0.0, 5.0, 0.0]])
    np.testing.assert_array_equal(fill_from_left(d), [[0.0, 2.0, 2.0, 2.0, 5.0, 5.0]])


def test_shape_mismatch_is_an_error(sim_frame):
    s = SgbmStereo(StereoConfig(), sim_frame.calibration)
    with pytest.raises(ValueError, match="differ in shape"):
        s.compute(sim_frame.left, sim_frame.right[:, :-1])


def _export_block_matcher(path, max_disp=48, channels=1, hw=None):
    """A small stereo 'network' with the backend's contract: a cost volume of 5x5 mean absolute
    differences and a soft-argmin over disparities, exported by torch to ONNX."""
    import torch

    class BlockMatcher(torch.nn.Module):
        def forward(self, left, right):
            costs = []
            for d in range(max_disp):
                shifted = torch.nn.functional.pad(right, (d, 0))[..., : right.shape[-1]]
                c = torch.abs(left - shifted).mean(dim=1, keepdim=True)
                costs.append(torch.nn.functional.avg_pool2d(c, 5, stride=1, padding=2))
            p = torch.softmax(-torch.cat(costs, dim=1) * 2000.0, dim=1)
            return (p * torch.arange(max_disp, dtype=left.dtype).view(1, -1, 1, 1)).sum(1, keepdim=True)

    h, w = hw or (240, 320)
    x = torch.rand(1, channels, h, w)
    torch.onnx.export(BlockMatcher(), (x, x), str(path), input_names=["left", "right"], output_names=["disparity"],
                      dynamo=False)


def test_onnx_backend_runs_an_exported_network(tmp_path, sim_frame):
    model = tmp_path / "bm.onnx"
    _export_block_matcher(model)
    f = sim_frame
    cfg = StereoConfig(backend="onnx", onnx_model=str(model), num_disparities=64)
    s = make_stereo_depth(cfg, f.calibration)
    assert isinstance(s, OnnxStereo) and s.provider == "CPUExecutionProvider"
    r = s.compute(f.left, f.right)
    ok = r.valid & (f.depth > 0)
    assert ok.mean() > 0.5
    rel = np.abs(r.depth[ok] - f.depth[ok]) / f.depth[ok]
    assert np.median(rel) < 0.05


def test_onnx_backend_resizes_to_a_fixed_model_size(tmp_path, sim_frame):
    model = tmp_path / "half.onnx"
    _export_block_matcher(model, max_disp=24, hw=(120, 160))  # half resolution
    f = sim_frame
    r = OnnxStereo(StereoConfig(backend="onnx", onnx_model=str(model)), f.calibration, model).compute(f.left, f.right)
    ok = r.valid & (f.depth > 0)
    rel = np.abs(r.depth[ok] - f.depth[ok]) / f.depth[ok]
    assert ok.mean() > 0.4 and np.median(rel) < 0.1


def test_onnx_backend_rejects_bad_models(tmp_path, sim_frame):
    cfg = StereoConfig(backend="onnx", onnx_model="x.onnx")
    with pytest.raises(FileNotFoundError, match="stereo ONNX model not found"):
        OnnxStereo(cfg, sim_frame.calibration, tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a loadable ONNX model"):
        OnnxStereo(cfg, sim_frame.calibration, tmp_path / "junk.onnx")
    import torch

    torch.onnx.export(torch.nn.Identity(), (torch.rand(1, 1, 8, 8),), str(tmp_path / "id.onnx"),
                      input_names=["image"], output_names=["out"], dynamo=False)
    with pytest.raises(ValueError, match="expected inputs 'left', 'right'"):
        OnnxStereo(cfg, sim_frame.calibration, tmp_path / "id.onnx")


def test_config_requires_a_model_for_onnx():
    with pytest.raises(ValueError, match="needs 'onnx_model'"):
        StereoConfig(backend="onnx")


def test_the_interface_imports_no_backend():
    """The backends depend on the stereo-depth interface, never the reverse (no import cycle)."""
    import ast
    import onboard.depth.stereo as interface

    tree = ast.parse(open(interface.__file__).read())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not imported & {"sgbm", "onnx_stereo", "factory"}
