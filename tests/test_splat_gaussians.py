"""The Gaussian map container and its 3DGS PLY files."""
import numpy as np
import pytest
import torch

from onboard.splat import GaussianMap, PlyError, load_ply, save_ply


def _map(n=5, isotropic=False):
    g = torch.Generator().manual_seed(0)
    return GaussianMap.create(torch.randn(n, 3, generator=g), 0.05 + torch.rand(n, 1 if isotropic else 3, generator=g),
                              torch.rand(n, 3, generator=g), 0.1 + 0.8 * torch.rand(n, generator=g),
                              quats=torch.randn(n, 4, generator=g), keyframe_ids=torch.arange(n), isotropic=isotropic)


def test_activations_live_in_one_place():
    m = _map()
    torch.testing.assert_close(m.scales, m.log_scales.exp())
    torch.testing.assert_close(m.opacities, torch.sigmoid(m.logit_opacities))
    torch.testing.assert_close(m.rotations.norm(dim=1), torch.ones(5))
    iso = _map(isotropic=True)
    assert iso.scales.shape == (5, 3) and torch.equal(iso.scales[:, 0], iso.scales[:, 2])


def test_remove_and_add_keep_adam_state_aligned_with_the_gaussians():
    m = _map(6)
    opt = m.optimizer({"means": 0.1, "colors": 0.1})
    (m.means.sum() * 2 + m.colors.sum()).backward()
    opt.step()
    moment = opt.state[m.means]["exp_avg"].clone()
    m.remove(torch.tensor([False, True, False, False, True, False]), opt)
    assert len(m) == 4 and m.keyframe_ids.tolist() == [0, 2, 3, 5]
    torch.testing.assert_close(opt.state[m.means]["exp_avg"], moment[[0, 2, 3, 5]])
    m.add(_map(3), opt)
    assert len(m) == 7 and opt.state[m.means]["exp_avg"].shape == (7, 3)
    assert opt.state[m.means]["exp_avg"][4:].abs().max() == 0
    # the optimizer steps the new tensors
    before = m.means.detach().clone()
    opt.zero_grad()
    m.means.sum().backward()
    opt.step()
    assert not torch.equal(before, m.means.detach())


def test_select_returns_an_independent_map():
    m = _map()
    s = m.select(torch.tensor([True, False, True, False, False]))
    assert len(s) == 2 and s.keyframe_ids.tolist() == [0, 2]
    with torch.no_grad():
        s.means += 1
    assert not torch.equal(s.means[0], m.means[0])


def test_wrong_shapes_are_refused():
    with pytest.raises(ValueError, match="log_scales"):
        GaussianMap(torch.zeros(2, 3), torch.zeros(2, 2), torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(2),
                    torch.zeros(2, dtype=torch.long))


@pytest.mark.parametrize("isotropic", [False, True])
def test_ply_round_trip(tmp_path, isotropic):
    m = _map(7, isotropic)
    save_ply(m, tmp_path / "map.ply")
    back = load_ply(tmp_path / "map.ply")
    assert back.isotropic == isotropic and len(back) == 7
    for a, b in zip(m.parameters().values(), back.parameters().values()):
        if a is m.quats:
            torch.testing.assert_close(m.rotations, back.rotations)
        else:
            torch.testing.assert_close(a.detach(), b.detach(), atol=1e-6, rtol=1e-5)
    assert back.keyframe_ids.tolist() == list(range(7))
    header = (tmp_path / "map.ply").read_bytes().split(b"end_header")[0].decode()
    for name in ("x", "f_dc_0", "opacity", "scale_2", "rot_3"):
        assert f"property float {name}\n" in header


def test_truncated_and_non_finite_ply_are_rejected_naming_the_file(tmp_path):
    save_ply(_map(), tmp_path / "ok.ply")
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "short.ply").write_bytes(data[:-10])
    with pytest.raises(PlyError, match="short.ply: truncated"):
        load_ply(tmp_path / "short.ply")
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    bad = bytearray(data)
    bad[header_end:header_end + 4] = np.float32(np.nan).tobytes()
    (tmp_path / "nan.ply").write_bytes(bytes(bad))
    with pytest.raises(PlyError, match="nan.ply: 1 vertices hold NaN"):
        load_ply(tmp_path / "nan.ply")
    (tmp_path / "text.ply").write_text("hello")
    with pytest.raises(PlyError, match="not a PLY file"):
        load_ply(tmp_path / "text.ply")


def test_check_finite_names_nan_and_infinity_and_accepts_finite_values_whose_sum_overflows():
    gm = GaussianMap.create(torch.zeros(3, 3), torch.full((3,), 0.1), torch.zeros(3, 3), torch.full((3,), 0.5))
    with torch.no_grad():
        gm.colors[:] = 3e38  # finite, but their float32 sum is infinite
    gm.check_finite()
    for bad in (float("nan"), float("inf")):
        with torch.no_grad():
            gm.colors[1, 2] = bad
        with pytest.raises(ValueError, match="colors holds 1 non-finite"):
            gm.check_finite()
