"""What does a fitted SDF do with its projected wavelet planes? ``python -m bench.wavelet_probe RUN_DIR [--png F]``

RUN_DIR is a scene's runs folder (e.g. runs/demo). Prints, from ``sdf/model/model.pt``: the share of
triplane cells the wavelet splat reached, the size of the first SDF layer's weights on each input
group (xyz, positional encoding, learned planes F, wavelet planes Z, fine levels, and with issue 16's
variants the fine wavelet splat and the pixel-aligned lookup), and the spread of the U-Net's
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
    from stages.sdf.wavelet_lookup import PixelWavelet
    ck = torch.load(Path(run_dir) / "sdf" / "model" / "model.pt", map_location="cpu", weights_only=False)
    p, sd = Params(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["params"].items()}), ck["state_dict"]
    c, cw, pe = p.plane_channels, ck["wavelet_channels"], p.pe_freqs
    if p.no_triplane or cw == 0:
        raise SystemExit(f"{run_dir}: this model has no wavelet features (no_triplane or no_wavelet)")
    ct = cw if p.wavelet_splat else 0                             # Z channels on the triplane
    W = sd["sdf.lins.0.weight"]                                   # [hidden, 3 + 6 pe + 3 (c + ct) + fine (+ splat, pixel)]
    off = 3 + 6 * pe
    feat = W[:, off:off + 3 * (c + ct)].reshape(W.shape[0], 3, c + ct)
    n_fine = (1 if p.fine_combine == "product" else 3) * p.fine_channels * len(p.fine)
    o_wf = off + 3 * (c + ct) + n_fine
    n_wf = 3 * (cw + 1) if p.wavelet_fine else 0
    z, planes = sd["wavelet_planes"], sd["planes"]                # [3, ct, R, R], [3, c, R, R]
    pixel = PixelWavelet(sd["pixel.proj"], sd["pixel.zmaps"], sd["pixel.depth"], p.pixel_band) if p.wavelet_pixel else None
    net = SDFNetwork(p, cw, z, sd.get("wavelet_fine"), pixel)
    net.load_state_dict(sd, strict=False)                          # models from before the variants lack their buffers
    with torch.no_grad():
        res = net.unet(torch.cat([planes, z], 1)) if net.unet is not None and ct else None
    return {"z_cells_reached": float((z.abs().sum(1) > 0).float().mean()) if ct else None,
            "first_layer_norm": {"xyz": float(W[:, :3].norm()), "pe": float(W[:, 3:off].norm()),
                                 "F": float(feat[:, :, :c].norm()), "Z": float(feat[:, :, c:].norm()),
                                 "fine": float(W[:, off + 3 * (c + ct):o_wf].norm()),
                                 "Z_fine_splat": float(W[:, o_wf:o_wf + n_wf].norm()) if n_wf else None,
                                 "Z_pixel": float(W[:, o_wf + n_wf:].norm()) if pixel is not None else None},
            "unet_residual_std": None if res is None else {"F": float(res[:, :c].std()), "Z": float(res[:, c:].std())},
            "F_std": float(planes.std()), "Z_std": float(z.std()) if ct else None, "z": z.numpy(), "planes": planes.numpy()}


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
    if p["z_cells_reached"] is not None:
        print(f"wavelet planes: {100 * p['z_cells_reached']:.1f}% of the cells reached by the splat; std Z {p['Z_std']:.3f}, "
              f"learned F {p['F_std']:.3f}")
    n = p["first_layer_norm"]
    extra = "".join(f", {k} {n[k]:.2f}" for k in ("Z_fine_splat", "Z_pixel") if n[k] is not None)
    print(f"first SDF layer |W| per input: xyz {n['xyz']:.2f}, PE {n['pe']:.2f}, F {n['F']:.2f}, Z {n['Z']:.2f}, "
          f"fine {n['fine']:.2f}{extra}")
    if p["unet_residual_std"]:
        print(f"U-Net residual std: on F channels {p['unet_residual_std']['F']:.3f}, on Z channels "
              f"{p['unet_residual_std']['Z']:.3f}")
    if a.png and p["z"].shape[1]:
        plane_png(p, a.png)
        print(f"planes: {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
