"""Training of the wavelet autoencoder: losses, random crops/flips, AdamW, checkpoints, resume.

Loss (per batch of depth crops x [B, 1, c, c], target bands T = DWT(x), predicted bands P =
decoder(z), z = mu + sigma * eps): ll_weight * L1(G*P_LL, G*T_LL) with G a Gaussian blur of
``blur_sigma`` px; high_weight * Charbonnier(P_{LH,HL,HH} - T_{LH,HL,HH}); kl_weight * the
per-element KL of N(mu, sigma) to N(0, 1) (SD/LiteVAE-style small KL); optionally adv_weight *
a hinge PatchGAN term on the decoded depth after ``adv_start`` steps. LR: 3% linear warm-up,
cosine decay to 10%. The training state is exactly what the checkpoint holds: model (and
discriminator), optimisers, step, the torch Generator that draws crops/flips/noise, the curve.
It is written atomically every ``checkpoint_every`` steps; a killed run resumes from it and ends
bit-identical to an uninterrupted one on CPU (same seed, same thread count).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from runner.files import atomic_write

from .haar import dwt, idwt
from .model import WaveletAE
from .params import Params


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur with reflect padding, x [B, C, h, w] -> same."""
    if sigma <= 0:
        return x
    r = max(1, int(math.ceil(2 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    C = x.shape[1]
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).repeat(C, 1, 1, 1), groups=C)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1).repeat(C, 1, 1, 1), groups=C)


def losses(pred: torch.Tensor, target: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
           cfg: Params) -> dict[str, torch.Tensor]:
    """pred/target Haar bands [B, 4, h, w]; mu/logvar [B, 4, h/2, w/2] -> named loss terms."""
    ll = (gaussian_blur(pred[:, :1], cfg.blur_sigma) - gaussian_blur(target[:, :1], cfg.blur_sigma)).abs().mean()
    d = pred[:, 1:] - target[:, 1:]
    eps = cfg.charbonnier_eps
    hi = (torch.sqrt(d * d + eps * eps) - eps).mean()
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean()
    return {"ll": ll, "high": hi, "kl": kl}


class PatchDisc(nn.Module):
    """Small PatchGAN on depth crops [B, 1, c, c] -> logits [B, 1, c/4, c/4] (optional term)."""

    def __init__(self, width: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(1, width, 4, 2, 1), nn.LeakyReLU(0.2),
                                 nn.Conv2d(width, 2 * width, 4, 2, 1), nn.LeakyReLU(0.2),
                                 nn.Conv2d(2 * width, 1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def sample_batch(maps: list[torch.Tensor], crop: int, batch: int, gen: torch.Generator) -> torch.Tensor:
    """Random crops (offsets on the 8-px latent grid) with random h/v flips -> [B, 1, crop, crop]."""
    out = []
    for _ in range(batch):
        m = maps[int(torch.randint(len(maps), (1,), generator=gen))]
        h, w = m.shape
        y = 8 * int(torch.randint((h - crop) // 8 + 1, (1,), generator=gen))
        x = 8 * int(torch.randint((w - crop) // 8 + 1, (1,), generator=gen))
        c = m[y:y + crop, x:x + crop]
        f = torch.randint(2, (2,), generator=gen)
        if f[0]:
            c = c.flip(1)
        if f[1]:
            c = c.flip(0)
        out.append(c)
    return torch.stack(out)[:, None]


def lr_at(step: int, cfg: Params) -> float:
    warm = max(1, int(0.03 * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


def fingerprint(maps: list[np.ndarray], cfg: Params) -> str:
    h = hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True).encode())
    for m in maps:
        h.update(np.ascontiguousarray(m, np.float32).tobytes())
    return h.hexdigest()


def _save(path: Path, state: dict) -> None:
    with atomic_write(path, "wb") as f:
        torch.save(state, f)


def train(maps: list[np.ndarray], cfg: Params, ckpt_dir: Path | None = None, device: str = "cpu",
          log: Callable[[str], None] = print, progress: Callable = lambda it, desc: it,
          stop_after: int | None = None) -> tuple[WaveletAE, list[dict]]:
    """Train on normalised maps (each [h, w], multiples of 8). Resumes from ``ckpt_dir/train.pt``
    when its fingerprint matches. ``stop_after`` (tests) stops after that many steps, as a kill would."""
    crop = min([cfg.crop] + [min(m.shape) // 8 * 8 for m in maps])
    if crop < 16:
        raise ValueError(f"depth maps too small for training ({crop} px); raise resolution")
    fp = fingerprint(maps, cfg)
    torch.manual_seed(cfg.seed)
    model = WaveletAE(cfg.width, cfg.enc_blocks, cfg.dec_blocks, cfg.skip).to(device)
    disc = PatchDisc().to(device) if cfg.adv_weight > 0 else None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.99))
    opt_d = torch.optim.AdamW(disc.parameters(), lr=cfg.lr, betas=(0.5, 0.9)) if disc else None
    gen = torch.Generator().manual_seed(cfg.seed)
    step, curve, acc = 0, [], {}
    ck = Path(ckpt_dir) / "train.pt" if ckpt_dir is not None else None
    if ck is not None:
        ck.parent.mkdir(parents=True, exist_ok=True)
    if ck is not None and ck.is_file():
        st = torch.load(ck, map_location=device, weights_only=False)
        if st.get("fingerprint") == fp:
            model.load_state_dict(st["model"]); opt.load_state_dict(st["opt"])
            if disc is not None:
                disc.load_state_dict(st["disc"]); opt_d.load_state_dict(st["opt_d"])
            gen.set_state(st["gen"]); step, curve, acc = st["step"], st["curve"], st["acc"]
            log(f"resumed training from checkpoint at step {step}/{cfg.steps}")
    tmaps = [torch.from_numpy(np.ascontiguousarray(m, np.float32)) for m in maps]

    def state() -> dict:
        return {"fingerprint": fp, "model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                "gen": gen.get_state(), "curve": curve, "acc": dict(acc), "config": asdict(cfg),
                "disc": disc.state_dict() if disc else None, "opt_d": opt_d.state_dict() if opt_d else None}

    model.train()
    t0, n0 = time.monotonic(), step
    for _ in progress(range(step, cfg.steps), "train"):
        x = sample_batch(tmaps, crop, cfg.batch, gen).to(device)  # [B, 1, c, c]
        noise = torch.randn(cfg.batch, 4, crop // 4, crop // 4, generator=gen).to(device)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        target = dwt(x)  # [B, 4, c/2, c/2]
        mu, logvar = model.encode(x)  # [B, 4, c/4, c/4]
        pred = model.decode_bands(mu + torch.exp(0.5 * logvar) * noise)  # [B, 4, c/2, c/2]
        terms = losses(pred, target, mu, logvar, cfg)
        loss = cfg.ll_weight * terms["ll"] + cfg.high_weight * terms["high"] + cfg.kl_weight * terms["kl"]
        use_adv = disc is not None and step >= cfg.adv_start
        if use_adv:
            terms["adv"] = -disc(idwt(pred)).mean()
            loss = loss + cfg.adv_weight * terms["adv"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if use_adv:
            d_loss = F.relu(1 - disc(x)).mean() + F.relu(1 + disc(idwt(pred).detach())).mean()
            opt_d.zero_grad(set_to_none=True); d_loss.backward(); opt_d.step()
        for k, v in {"loss": loss, **terms}.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        step += 1
        if step % 10 == 0 or step == cfg.steps:
            n = 10 if step % 10 == 0 else step % 10
            curve.append({"step": step, **{k: v / n for k, v in acc.items()}})
            acc = {}
            if step % 50 == 0:
                rate = (step - n0) / max(1e-9, time.monotonic() - t0)
                log(f"step {step}/{cfg.steps} loss {curve[-1]['loss']:.5f} "
                    f"({rate:.1f} it/s, ETA {(cfg.steps - step) / max(rate, 1e-9):.0f} s)")
        if ck is not None and (step % cfg.checkpoint_every == 0 or step == cfg.steps):
            _save(ck, state())
        if stop_after is not None and step - n0 >= stop_after:
            break
    model.eval()
    return model, curve
