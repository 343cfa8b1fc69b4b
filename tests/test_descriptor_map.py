"""The dense descriptor map read at points equals kornia's materialised ALIKED map."""
import numpy as np
import pytest
import torch

from onboard.config import FeatureConfig
from onboard.frontend.descriptor_map import dense_map, sample_descriptors
from onboard.frontend.features import AlikedExtractor


def test_sampling_equals_grid_sample_on_the_materialised_map():
    torch.manual_seed(0)
    comps = [torch.randn(1, 32, 96 // s, 128 // s) for s in (1, 2, 8, 32)]
    full = dense_map(comps)
    pts = torch.rand(500, 2) * torch.tensor([140.0, 110.0]) - 6  # some outside the image
    grid = (pts / torch.tensor([127.0, 95.0]) * 2 - 1).view(1, 1, -1, 2)
    expected = torch.nn.functional.grid_sample(full, grid, align_corners=True)[0, :, 0].t()
    torch.testing.assert_close(sample_descriptors(comps, pts, 96, 128), expected, atol=1e-5, rtol=1e-4)


def test_onnx_components_rebuild_kornias_dense_map():
    kornia = pytest.importorskip("kornia")  # set-up installs it (extra "export")
    from skimage import data

    from models.export_features import load_weights

    image = data.astronaut()[::2, ::2][:224, :256]  # 256 x 224 RGB
    f = AlikedExtractor(FeatureConfig(detect_scale=1.0)).extract(image, with_descriptor_map=True)
    net = kornia.feature.ALIKED("aliked-n16")
    net.load_state_dict(load_weights("aliked-n16.pth"))
    net.eval()
    with torch.no_grad():
        expected, _ = net.extract_dense_map(torch.from_numpy(image / 255.0).float().permute(2, 0, 1)[None])
    pts = np.random.default_rng(0).uniform([0, 0], [255, 223], (300, 2)).astype(np.float32)
    grid = (torch.from_numpy(pts) / torch.tensor([255.0, 223.0]) * 2 - 1).view(1, 1, -1, 2)
    want = torch.nn.functional.grid_sample(expected, grid, align_corners=True)[0, :, 0].t().numpy()
    np.testing.assert_allclose(f.descriptor_map.sample(pts), want, atol=1e-4)
