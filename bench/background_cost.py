"""Cost of the sdf stage's background model: a rendering step with ``background: nerf`` against
``constant``, same Params otherwise (the quick profile's sizes), ABBA-interleaved, in CPU seconds.

    python -m bench.background_cost [--steps 20] [--repeat 2]

A step here is what the loop does for the colour batch: the U-Net over the planes, ``render_rays`` on
``rays`` rays with the Eikonal points, the backward pass and Adam; the patch batch (which the
background does not touch) is left out, so the ratio is an upper bound of the whole step's.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from stages.sdf import Params
from stages.sdf.model import SDFNetwork
from stages.sdf.render import render_rays


def _rays(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from cameras at distance 2.4 aimed near the centre (unit frame): most hit the sphere."""
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1) * 2.4
    d = torch.nn.functional.normalize(-o + 0.6 * torch.randn(n, 3, generator=gen), dim=-1)
    return o, d


def step_seconds(p: Params, steps: int) -> float:
    """Median CPU seconds of one colour-batch step (forward, backward, Adam) under ``p``, one thread
    (CPU time: the machine is shared, and wall time follows the load)."""
    torch.manual_seed(0)
    net = SDFNetwork(p, 4)
    opt = torch.optim.Adam(net.param_groups(p))
    gen = torch.Generator().manual_seed(0)
    times = []
    for k in range(steps + 2):
        o, d = _rays(p.rays, gen)
        eik = torch.rand(p.eik_points, 3, generator=gen) * 2 - 1
        t0 = time.process_time()
        r = render_rays(net, net.fused_planes(), o, d, p, gen, extra_points=eik)
        loss = r.color.mean() + 0.1 * ((r.eik_grad.norm(dim=-1) - 1) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if k >= 2:                       # two warm-up steps
            times.append(time.process_time() - t0)
    return sorted(times)[len(times) // 2]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=2, help="ABBA rounds")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = Params()
    const, nerf = replace(base, background="constant"), replace(base, background="nerf")
    t = {"constant": [], "nerf": []}
    for _ in range(a.repeat):
        for name, p in (("constant", const), ("nerf", nerf), ("nerf", nerf), ("constant", const)):
            t[name].append(step_seconds(p, a.steps))
    med = {k: sorted(v)[len(v) // 2] for k, v in t.items()}
    out = {"step_cpu_seconds": med, "ratio_nerf_vs_constant": round(med["nerf"] / med["constant"], 3),
           "rays": base.rays, "bg_samples": base.bg_samples, "runs": t}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
