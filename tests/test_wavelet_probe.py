"""bench.wavelet_probe on a tiny saved SDF model with known wavelet planes."""
from __future__ import annotations

from dataclasses import asdict

import pytest
import torch

from bench.wavelet_probe import main, probe
from stages.sdf.model import SDFNetwork
from stages.sdf.params import Params


def _save(tmp_path, p, cw, z):
    net = SDFNetwork(p, cw, z)
    d = tmp_path / "sdf" / "model"
    d.mkdir(parents=True)
    torch.save({"params": asdict(p), "wavelet_channels": net.wavelet_channels, "state_dict": net.state_dict()},
               d / "model.pt")


def test_probe_reports_reach_and_zero_initial_z_weights(tmp_path, capsys):
    p = Params(plane_res=16, plane_channels=4, unet_base=4, hidden=16, feature_dim=8, fine_levels=(32,))
    z = torch.zeros(3, 2, 16, 16)
    z[:, :, :4, :8] = 1.0                                    # 32 of 256 cells on every plane
    _save(tmp_path, p, 2, z)
    p = probe(tmp_path)
    assert p["first_layer_norm"]["fine"] > 0
    assert p["z_cells_reached"] == pytest.approx(32 / 256)
    assert p["first_layer_norm"]["Z"] == 0.0 < p["first_layer_norm"]["F"]   # Z weights start at zero
    assert p["unet_residual_std"] == {"F": 0.0, "Z": 0.0}                  # zero-initialised 1x1 conv
    assert main([str(tmp_path), "--png", str(tmp_path / "p.png")]) == 0 and (tmp_path / "p.png").stat().st_size > 0
    assert "12.5% of the cells" in capsys.readouterr().out


def test_probe_refuses_a_model_without_wavelet_planes(tmp_path):
    _save(tmp_path, Params(plane_res=16, plane_channels=4, unet_base=4, hidden=16, no_wavelet=True), 2, None)
    with pytest.raises(SystemExit, match="no wavelet features"):
        probe(tmp_path)


def test_probe_reads_the_variant_features(tmp_path, capsys):
    """A pixel-lookup + fine-splat model: no Z on the triplane; the variants' weight groups are found,
    and the decoder's weights on them are what was set."""
    from stages.sdf.wavelet_lookup import PixelWavelet
    p = Params(plane_res=16, plane_channels=4, unet_base=4, hidden=16, feature_dim=8, fine_levels=(32,),
               wavelet_lookup="pixel", wavelet_fine_res=32)
    pw = PixelWavelet(torch.zeros(2, 3, 4), torch.zeros(2, 2, 4, 4), torch.zeros(2, 2, 8, 8), 0.02)
    net = SDFNetwork(p, 2, None, torch.zeros(3, 3, 32, 32), pw)
    with torch.no_grad():
        net.sdf.lins[0].weight[:, -3:] = 1.0                 # the pixel lookup's 3 channels (Cw + 1)
    d = tmp_path / "sdf" / "model"
    d.mkdir(parents=True)
    torch.save({"params": asdict(p), "wavelet_channels": 2, "state_dict": net.state_dict()}, d / "model.pt")
    n = probe(tmp_path)["first_layer_norm"]
    assert n["Z"] == 0.0 and n["Z_fine_splat"] == 0.0 and n["Z_pixel"] == pytest.approx(16 ** 0.5 * 3 ** 0.5)
    assert main([str(tmp_path)]) == 0 and "Z_pixel 6.93" in capsys.readouterr().out
