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
