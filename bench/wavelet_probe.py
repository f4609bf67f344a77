"""What does a fitted SDF do with its projected wavelet planes? ``python -m bench.wavelet_probe RUN_DIR [--png F]``

RUN_DIR is a scene's runs folder (e.g. runs/demo). Prints, from ``sdf/model/model.pt``: the share of
triplane cells the wavelet splat reached, the size of the first SDF layer's weights on each input
group (xyz, positional encoding, learned planes F, wavelet planes Z), and the spread of the U-Net's
residual on the F and Z channels. ``--png`` writes the three Z planes (4 channels each) beside two
learned channels, one row per plane (xy, xz, yz), each tile min-max scaled.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch


def probe(run_dir: Path) -> dict:
    from stages.sdf.model import SDFNetwork
    from stages.sdf.params import Params
    ck = torch.load(Path(run_dir) / "sdf" / "model" / "model.pt", map_location="cpu", weights_only=False)
    p, sd = Params(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["params"].items()}), ck["state_dict"]
    c, cw, pe = p.plane_channels, ck["wavelet_channels"], p.pe_freqs
    if p.no_triplane or cw == 0:
        raise SystemExit(f"{run_dir}: this model has no wavelet planes (no_triplane or no_wavelet)")
    W = sd["sdf.lins.0.weight"]                                   # [hidden, 3 + 6 pe + 3 (c + cw) + fine]
    off = 3 + 6 * pe
    feat = W[:, off:off + 3 * (c + cw)].reshape(W.shape[0], 3, c + cw)
    z, planes = sd["wavelet_planes"], sd["planes"]                # [3, cw, R, R], [3, c, R, R]
    net = SDFNetwork(p, cw, z)
    net.load_state_dict(sd)
    with torch.no_grad():
        res = net.unet(torch.cat([planes, z], 1)) if net.unet is not None else None
    return {"z_cells_reached": float((z.abs().sum(1) > 0).float().mean()),
            "first_layer_norm": {"xyz": float(W[:, :3].norm()), "pe": float(W[:, 3:off].norm()),
                                 "F": float(feat[:, :, :c].norm()), "Z": float(feat[:, :, c:].norm()),
                                 "fine": float(W[:, off + 3 * (c + cw):].norm())},
            "unet_residual_std": None if res is None else {"F": float(res[:, :c].std()), "Z": float(res[:, c:].std())},
            "F_std": float(planes.std()), "Z_std": float(z.std()), "z": z.numpy(), "planes": planes.numpy()}


def plane_png(p: dict, path: Path) -> None:
    import cv2
    rows = []
    for k in range(3):
        tiles = [p["z"][k, i] for i in range(p["z"].shape[1])] + [p["planes"][k, 0], p["planes"][k, 1]]
        rows.append(np.concatenate([cv2.resize(((a - a.min()) / (np.ptp(a) + 1e-9) * 255).astype(np.uint8),
                                               (160, 160), interpolation=cv2.INTER_NEAREST) for a in tiles], 1))
    cv2.imwrite(str(path), np.concatenate(rows, 0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.wavelet_probe")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--png", type=Path)
    a = ap.parse_args(argv)
    p = probe(a.run_dir)
    print(f"wavelet planes: {100 * p['z_cells_reached']:.1f}% of the cells reached by the splat; std Z {p['Z_std']:.3f}, "
          f"learned F {p['F_std']:.3f}")
    n = p["first_layer_norm"]
    print(f"first SDF layer |W| per input: xyz {n['xyz']:.2f}, PE {n['pe']:.2f}, F {n['F']:.2f}, Z {n['Z']:.2f}")
    if p["unet_residual_std"]:
        print(f"U-Net residual std: on F channels {p['unet_residual_std']['F']:.3f}, on Z channels "
              f"{p['unet_residual_std']['Z']:.3f}")
    if a.png:
        plane_png(p, a.png)
        print(f"planes: {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
