"""wavelet_ae: Haar vs PyWavelets, model shapes and init, normalisation, deterministic resume,
view selection, and the stage end to end on tiny synthetic depth (schemas, bytes, pretrained)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from data_schemas.payload import check_artifact
from runner.context import StageContext, StageInputError
from stages.common.io import read_index, write_exr, write_image_set, write_json
from stages.wavelet_ae import Params, run
from stages.wavelet_ae.data import fit_size, normalise
from stages.wavelet_ae.features import select_views
from stages.wavelet_ae.haar import dwt, idwt, multiscale_dwt
from stages.wavelet_ae.model import WaveletAE
from stages.wavelet_ae.train import train


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: one intra-op thread is faster and immune to other processes on the cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_haar_matches_pywt_and_inverts():
    pywt = pytest.importorskip("pywt")
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(2, 3, 16, 12)))
    y = dwt(x)  # [2, 12, 8, 6]
    for b in range(2):
        for c in range(3):
            cA, (cH, cV, cD) = pywt.dwt2(x[b, c].numpy(), "haar")
            for k, ref in enumerate((cA, cH, cV, cD)):
                assert np.abs(y[b, 4 * c + k].numpy() - ref).max() < 1e-6
    assert torch.allclose(idwt(y), x, atol=1e-12)
    xs = x[:1, :1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: idwt(dwt(t) * 2.0), (xs[..., :4, :4],))


def test_model_shapes_and_bicubic_init():
    torch.manual_seed(0)
    m = WaveletAE(width=4).eval()
    x = torch.rand(2, 1, 64, 48) * 2 - 1
    mu, logvar = m.encode(x)
    assert mu.shape == logvar.shape == (2, 4, 16, 12)
    ws = multiscale_dwt(x)
    assert [tuple(w.shape) for w in ws] == [(2, 4, 32, 24), (2, 4, 16, 12), (2, 4, 8, 6)]
    assert torch.allclose(mu, ws[1], atol=1e-6)  # untrained: Z_wave = Haar bands of the 1/2 map
    ref = F.interpolate(F.avg_pool2d(x, 2), scale_factor=2, mode="bicubic", align_corners=False)
    assert torch.allclose(m(x), ref, atol=1e-5)  # untrained AE == bicubic of the 1/2-scale map


def _blob(seed: int, h: int = 40, w: int = 48) -> np.ndarray:
    r = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    rr = ((yy - h / 2) / (0.4 * h)) ** 2 + ((xx - w / 2) / (0.4 * w)) ** 2
    d = 2.0 + 0.3 * rr + 0.02 * np.sin(xx * r.uniform(0.5, 1.5)) + 0.01 * r.normal(size=(h, w))
    return np.where(rr < 1, d, 0).astype(np.float32)


def test_normalise_range_fill_and_size():
    d = _blob(0, 75, 100)
    v = normalise(d, (d > 0).astype(np.float32), 64, 1.0, 0.0, "a")
    assert v.depth.shape == fit_size(75, 100, 64) == (48, 64)
    assert v.depth.min() >= -1 and v.depth.max() <= 1 and np.all(v.depth[~v.valid] > 0.5)
    assert abs(v.depth[v.valid].min() + 1) < 0.05
    with pytest.raises(StageInputError):
        normalise(np.zeros((8, 8), np.float32), None, 8, 1.0, 0.0, "empty")


def test_train_resume_is_bit_identical(tmp_path):
    maps = [normalise(_blob(i, 32, 32), None, 32, 1.0, 0.0, str(i)).depth for i in range(3)]
    cfg = Params(steps=12, batch=2, crop=16, width=4, checkpoint_every=4, seed=3)
    full, curve = train(maps, cfg, tmp_path / "a", log=lambda s: None)
    train(maps, cfg, tmp_path / "b", log=lambda s: None, stop_after=6)  # "killed" after step 6 (ckpt at 4)
    resumed, curve_b = train(maps, cfg, tmp_path / "b", log=lambda s: None)
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    assert curve == curve_b and curve[-1]["step"] == 12 and np.isfinite(curve[-1]["loss"])


def test_adversarial_term_trains_and_resumes(tmp_path):
    maps = [normalise(_blob(i, 32, 32), None, 32, 1.0, 0.0, str(i)).depth for i in range(2)]
    cfg = Params(steps=6, batch=2, crop=16, width=4, checkpoint_every=3, adv_weight=0.1, adv_start=2)
    full, curve = train(maps, cfg, tmp_path / "a", log=lambda s: None)
    train(maps, cfg, tmp_path / "b", log=lambda s: None, stop_after=4)
    resumed, _ = train(maps, cfg, tmp_path / "b", log=lambda s: None)
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), resumed.state_dict().values()))
    assert "adv" in curve[-1] and np.isfinite(curve[-1]["adv"])


def test_select_views():
    ids, sc = ["a", "b", "c", "d"], {"a": 1.0, "b": 3.0, "c": 2.0, "d": 3.0}
    assert select_views(ids, sc, "all", 2, ()) == ids
    assert select_views(ids, sc, "top_k", 2, ()) == ["b", "d"]
    assert select_views(ids, sc, "ids", 0, ("c", "a")) == ["a", "c"]
    with pytest.raises(StageInputError):
        select_views(ids, sc, "ids", 0, ("zz",))


def _depth_set(root: Path, n: int = 4) -> tuple[Path, Path]:
    dd = root / "depth"
    dd.mkdir(parents=True)
    ents, imgs = [], []
    for i in range(n):
        d = _blob(i)
        write_exr(dd / f"v{i}.exr", d)
        write_exr(dd / f"v{i}_c.exr", (d > 0).astype(np.float32))
        ents.append({"id": f"v{i}", "depth": f"v{i}.exr", "confidence": f"v{i}_c.exr", "width": 48, "height": 40})
        imgs.append((np.random.default_rng(i).random((40, 48, 3)) * 255 * (i + 1) / n).astype(np.uint8))
    write_json(dd / "index.json", {"schema": "depth_set", "frame": "unit", "units": "unit sphere", "depths": ents})
    write_image_set(root / "images", [f"v{i}" for i in range(4)], imgs)
    return dd, root / "images"


def _run(tmp: Path, dd: Path, im: Path, **kw) -> StageContext:
    ctx = StageContext.for_test(tmp, inputs={"depth": dd, "images": im}, outputs=["model", "features", "figures"])
    p = dict(resolution=32, width=4, steps=6, batch=2, crop=16, checkpoint_every=3, holdout_every=2,
             select="top_k", select_k=2, figure_views=1)
    run(ctx, Params(**{**p, **kw}))
    return ctx


def test_stage_end_to_end_deterministic_and_pretrained(tmp_path):
    dd, im = _depth_set(tmp_path / "in")
    a = _run(tmp_path / "a", dd, im)
    for name, kind in (("model", "wavelet_model"), ("features", "wavelet_features"), ("figures", "figures")):
        check_artifact(a.output(name), kind, name)
    idx = read_index(a.output("features"))
    assert idx["channels"] == 4 and len(idx["selected"]) == 2 and len(idx["features"]) == 4
    z = np.load(a.output("features") / idx["features"][0]["file"])
    assert z.dtype == np.float32 and z.shape == (4, 6, 8) == tuple(idx["features"][0]["shape"])
    heldout = read_index(a.output("model"))["heldout"]
    assert heldout["views"] == ["v1", "v3"] and "ae_valid_psnr" in heldout["mean"]
    b = _run(tmp_path / "b", dd, im)  # same inputs -> same bytes (cache-friendly)
    for f in ("model/model.pt", "features/v1.npy", "features/index.json", "model/index.json"):
        assert (tmp_path / "a/out" / f).read_bytes() == (tmp_path / "b/out" / f).read_bytes(), f
    c = _run(tmp_path / "c", dd, im, pretrained=str(a.output("model")), steps=1)
    assert read_index(c.output("model"))["config"]["train"] is None
    assert np.array_equal(np.load(c.output("features") / "v1.npy"), np.load(a.output("features") / "v1.npy"))


def test_stage_refuses_missing_depth_index(tmp_path):
    (tmp_path / "empty").mkdir()
    ctx = StageContext.for_test(tmp_path, inputs={"depth": tmp_path / "empty", "images": None},
                                outputs=["model", "features", "figures"])
    with pytest.raises(StageInputError, match="index.json"):
        run(ctx, Params())
