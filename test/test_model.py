"""MPTF-Net: shapes, gradients, ablations, exact cyclic-shift invariance, and the
vectorised attention / NetVLAD / blur-pool checked against plain loop implementations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mptf_ros.bench.model import calibrate_batchnorm
from mptf_ros.model import ModelConfig, MPTFNet
from mptf_ros.model.backbone import AzConv, BlurPool
from mptf_ros.model.fusion import ColumnAttention, CrossViewFusion, NoFusion
from mptf_ros.model.netvlad import NetVLAD

PAPER_PARAMS = 35.83e6


def _inputs(batch: int, rows: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse images like real projections (many empty pixels)."""
    g = torch.Generator().manual_seed(seed)
    riv = torch.rand(batch, 2, rows, 1056, generator=g) * (torch.rand(batch, 1, rows, 1056, generator=g) > 0.4)
    bev = torch.rand(batch, 4, rows, 1056, generator=g) * (torch.rand(batch, 1, rows, 1056, generator=g) > 0.7)
    return riv, bev


def _calibrated(cfg: ModelConfig) -> MPTFNet:
    """Random weights with BatchNorm statistics of real-looking inputs: without them every
    input gives nearly the same descriptor and a shift test would prove little."""
    torch.manual_seed(0)
    return calibrate_batchnorm(MPTFNet(cfg), *_inputs(2, cfg.rows, seed=7))


def _params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_output_shape_and_unit_norm() -> None:
    torch.manual_seed(0)
    model = MPTFNet(ModelConfig.small()).eval()
    riv, bev = _inputs(2, 32)
    with torch.no_grad():
        out = model(riv, bev)
    assert out.shape == (2, 256) and out.dtype == torch.float32
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    assert not torch.allclose(out[0], out[1])  # different inputs, different descriptors


def test_paper_config_parameter_count_matches_paper() -> None:
    for rows in (32, 64):
        n = _params(MPTFNet(ModelConfig.paper(rows=rows)))
        assert abs(n / PAPER_PARAMS - 1) < 0.10, n


def test_shipped_config_fits_budget() -> None:
    n = _params(MPTFNet(ModelConfig.shipped()))
    assert n <= 12e6 and n * 2 <= 25 * 2**20


def test_gradients_reach_both_backbones() -> None:
    torch.manual_seed(0)
    model = MPTFNet(ModelConfig.small()).train()
    riv, bev = _inputs(2, 32)
    out = model(riv, bev)
    (out[0] * out[1]).sum().backward()
    for backbone in (model.riv_backbone, model.bev_backbone):
        for module in (backbone.stem.conv.conv, backbone.stages[0][0].conv1.conv, backbone.stages[3][0].conv2.conv):
            assert module.weight.grad is not None and module.weight.grad.abs().sum() > 0
    # The fusion carries gradient across views: the RIV stem gets gradient through BEV tokens.
    assert model.fusions[0].attn_bev.kv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("bev", ["ndt", "standard"])
@pytest.mark.parametrize("fusion_scales", [4, 2, 1])
@pytest.mark.parametrize("attention", ["cross", "self"])
def test_every_ablation_builds_and_runs(bev: str, fusion_scales: int, attention: str) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig.small(bev=bev, fusion_scales=fusion_scales, attention=attention)
    model = MPTFNet(cfg).eval()
    fused = [isinstance(f, CrossViewFusion) for f in model.fusions]
    assert fused == {4: [True] * 4, 2: [False, False, True, True], 1: [False] * 4}[fusion_scales]
    assert all(isinstance(f, NoFusion) for f, on in zip(model.fusions, fused) if not on)
    assert all(f.cross == (attention == "cross") for f, on in zip(model.fusions, fused) if on)
    with torch.no_grad():
        out = model(*_inputs(1, 32))
    assert out.shape == (1, 256) and torch.isfinite(out).all()


def test_fusion_exchanges_information_only_in_cross_mode() -> None:
    """With cross attention the RIV branch output depends on the BEV input at the same level;
    with self attention (and no later mixing) it does not."""
    torch.manual_seed(0)
    riv = torch.randn(1, 16, 4, 12)
    bev1, bev2 = torch.randn(1, 16, 4, 12), torch.randn(1, 16, 4, 12)
    for cross in (True, False):
        fusion = CrossViewFusion(16, 2, 1, cross=cross).eval()
        r1, _ = fusion(riv, bev1)
        r2, _ = fusion(riv, bev2)
        assert (not torch.allclose(r1, r2)) == cross


@pytest.mark.parametrize(
    "cfg",
    [ModelConfig.small(), ModelConfig.paper(rows=32), ModelConfig.paper(rows=64)],
    ids=["small-32", "paper-32", "paper-64"],
)
def test_cyclic_shift_by_azimuth_stride_gives_same_descriptor(cfg: ModelConfig) -> None:
    model = _calibrated(cfg)
    stride = model.azimuth_stride
    assert cfg.width % stride == 0
    riv, bev = _inputs(1, cfg.rows)
    shift = 5 * stride
    with torch.no_grad():
        ref = model(riv, bev)
        shifted = model(torch.roll(riv, shift, dims=-1), torch.roll(bev, shift, dims=-1))
        other = model(*_inputs(1, cfg.rows, seed=1))
    assert (ref - shifted).abs().max().item() < 1e-5
    assert (ref - other).abs().max().item() > 1e-2  # the check can fail: other inputs differ


def test_cyclic_shift_by_other_amount_is_exact_on_features_only_for_stride_multiples() -> None:
    """The stem output moves with the input for any shift; the last level only for multiples
    of the stride (a sanity check that azimuth_stride is the real total stride)."""
    torch.manual_seed(0)
    model = MPTFNet(ModelConfig.small()).eval()
    riv, bev = _inputs(1, 32)
    s = model.azimuth_stride
    with torch.no_grad():
        def last(r: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            x, y = model.riv_backbone.stem(r), model.bev_backbone.stem(b)
            for rs, bs, fu in zip(model.riv_backbone.stages, model.bev_backbone.stages, model.fusions):
                x, y = fu(rs(x), bs(y))
            return x
        ref = last(riv, bev)
        assert ref.shape[-1] * s == 1056
        moved = last(torch.roll(riv, 2 * s, -1), torch.roll(bev, 2 * s, -1))
        assert torch.allclose(torch.roll(ref, 2, -1), moved, atol=1e-5)


def test_blurpool_is_shift_equivariant_and_low_pass() -> None:
    torch.manual_seed(0)
    pool = BlurPool(3, 2, 4)
    x = torch.randn(1, 3, 8, 64)
    y = pool(x)
    assert y.shape == (1, 3, 4, 16)
    assert torch.allclose(pool(torch.roll(x, 8, -1)), torch.roll(y, 2, -1), atol=1e-6)
    # A constant map stays constant along azimuth (weights sum to 1, circular padding).
    c = pool(torch.ones(1, 3, 8, 64))
    assert torch.allclose(c[:, :, 1:-1], torch.ones_like(c[:, :, 1:-1]), atol=1e-6)
    # A one-column impulse is spread over several output columns (anti-aliasing).
    imp = torch.zeros(1, 3, 8, 64)
    imp[..., 9] = 1.0
    assert (pool(imp)[0, 0, 2] > 0).sum() >= 2


def test_azconv_wraps_around_azimuth_and_zero_pads_rows() -> None:
    torch.manual_seed(0)
    conv = AzConv(2, 3)
    x = torch.randn(1, 2, 5, 20)
    ref = F.conv2d(torch.cat([x[..., -1:], x, x[..., :1]], dim=-1), conv.conv.weight, padding=(1, 0))
    assert torch.allclose(conv(x), ref, atol=1e-6)


def _loop_attention(att: ColumnAttention, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """Plain per-column, per-head attention: the oracle for the broadcast implementation."""
    n, hq, c = query.shape
    out = torch.zeros(n, hq, c)
    wq, bq = att.q.weight, att.q.bias
    wk, wv = att.kv.weight[:c], att.kv.weight[c:]
    bk, bv = att.kv.bias[:c], att.kv.bias[c:]
    d = att.head_dim
    for col in range(n):
        q = query[col] @ wq.T + bq
        k = context[col] @ wk.T + bk
        v = context[col] @ wv.T + bv
        heads = []
        for h in range(att.heads):
            sl = slice(h * d, (h + 1) * d)
            w = torch.softmax(q[:, sl] @ k[:, sl].T / math.sqrt(d), dim=-1)
            heads.append(w @ v[:, sl])
        out[col] = torch.cat(heads, dim=1) @ att.out.weight.T + att.out.bias
    return out


def test_column_attention_matches_loop_oracle() -> None:
    torch.manual_seed(0)
    att = ColumnAttention(12, 3)
    query, context = torch.randn(7, 4, 12), torch.randn(7, 5, 12)
    with torch.no_grad():
        assert torch.allclose(att(query, context), _loop_attention(att, query, context), atol=1e-5)


def test_netvlad_matches_loop_oracle() -> None:
    torch.manual_seed(0)
    vlad = NetVLAD(6, 4, 5).eval()
    with torch.no_grad():
        for bn in (vlad.assign_bn, vlad.proj_bn, vlad.gate.bn):
            bn.running_mean.uniform_(-0.2, 0.2)
            bn.running_var.uniform_(0.5, 2.0)
        x = torch.randn(2, 6, 3, 5)
        out = vlad(x)
        for i in range(2):
            feats = x[i].reshape(6, -1).T  # (N, D)
            logits = feats @ vlad.assign.weight[:, :, 0, 0].T
            bn = vlad.assign_bn
            logits = (logits - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias
            a = torch.softmax(logits, dim=1)  # (N, K)
            v = torch.stack([(a[:, k:k + 1] * (feats - vlad.centres[k])).sum(0) for k in range(4)])
            v = torch.stack([row / row.norm() for row in v]).flatten()
            v = v / v.norm()
            y = vlad.proj_bn(vlad.proj(v[None]))
            y = vlad.gate(y)
            assert torch.allclose(out[i], y[0], atol=1e-5)


def test_bad_inputs_and_configs_raise_clear_errors() -> None:
    model = MPTFNet(ModelConfig.small()).eval()
    riv, bev = _inputs(1, 32)
    with pytest.raises(ValueError, match="riv must be"):
        model(riv[:, :1], bev)
    with pytest.raises(ValueError, match="32x1056"):
        model(riv[..., :512], bev[..., :512])
    with pytest.raises(ValueError, match="bev"):
        ModelConfig.small(bev="bogus")
    with pytest.raises(ValueError, match="attention"):
        ModelConfig.small(attention="both")
    with pytest.raises(ValueError, match="fusion_scales"):
        ModelConfig.small(fusion_scales=3)
    with pytest.raises(ValueError, match="divide width"):
        ModelConfig.small(az_strides=(2, 2, 2, 2, 7))
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        ModelConfig.from_dict({"rows": 32, "colour": "red"})


def test_config_round_trip_and_strides() -> None:
    for cfg in (ModelConfig.small(), ModelConfig.shipped(rows=64), ModelConfig.paper(attention="self")):
        again = ModelConfig.from_dict(cfg.to_dict())
        assert again == cfg and hash(again) == hash(cfg)
        assert 1056 % cfg.azimuth_stride == 0
        assert MPTFNet(cfg).azimuth_stride == cfg.azimuth_stride
    assert ModelConfig.paper().descriptor_dim == 256 and ModelConfig.paper().width == 1056


def test_small_config_is_fast_enough_for_tests() -> None:
    import time

    torch.manual_seed(0)
    model = MPTFNet(ModelConfig.small()).eval()
    riv, bev = _inputs(2, 32)
    with torch.no_grad():
        model(riv, bev)
        best = min(_timed(model, riv, bev, time) for _ in range(3))
    assert best < 0.5, best  # budget 0.2 s on an idle machine; generous for shared CPUs


def _timed(model: MPTFNet, riv: torch.Tensor, bev: torch.Tensor, time: object) -> float:
    t0 = time.process_time()  # CPU time: robust to other processes on the machine
    model(riv, bev)
    return time.process_time() - t0


def test_real_scan_descriptor_is_finite_and_unit() -> None:
    from conftest import real_scan_path

    from mptf_ros.descriptors.projection import ndt_bev, range_image
    from mptf_ros.sensors.pointcloud import load_scan
    from mptf_ros.sensors.sensor_config import SensorConfig

    cloud = load_scan(real_scan_path("nuscenes"), "nuscenes")
    sensor = SensorConfig.nuscenes()
    riv = torch.from_numpy(range_image(cloud.xyz, cloud.intensity, sensor))[None]
    bev = torch.from_numpy(ndt_bev(cloud.xyz, cloud.intensity, sensor))[None]
    model = _calibrated(ModelConfig.small())
    with torch.no_grad():
        out = model(riv, bev)
        shifted = model(torch.roll(riv, model.azimuth_stride * 3, -1), torch.roll(bev, model.azimuth_stride * 3, -1))
    assert torch.isfinite(out).all() and abs(out.norm().item() - 1) < 1e-5
    assert (out - shifted).abs().max().item() < 1e-5
    assert np.isfinite(out.numpy()).all()


pytestmark = pytest.mark.usefixtures("one_torch_thread")
