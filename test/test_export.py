"""Model files: TorchScript export that torch.jit.load alone runs, load_model for the
node (sensor check, fp16 files, numpy in / numpy out), checkpoints and ``mptf export``."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from mptf_ros.bench.model import calibrate_batchnorm
from mptf_ros.model import (
    ModelConfig,
    MPTFNet,
    export_torchscript,
    load_checkpoint,
    load_model,
    model_from_checkpoint,
    save_checkpoint,
)
from mptf_ros.model.export import META_NAME
from mptf_ros.sensors.sensor_config import SensorConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(batch: int, rows: int = 32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    riv = torch.rand(batch, 2, rows, 1056, generator=g) * (torch.rand(batch, 1, rows, 1056, generator=g) > 0.4)
    bev = torch.rand(batch, 4, rows, 1056, generator=g) * (torch.rand(batch, 1, rows, 1056, generator=g) > 0.7)
    return riv, bev


@pytest.fixture(scope="module")
def model() -> MPTFNet:
    torch.manual_seed(0)
    return calibrate_batchnorm(MPTFNet(ModelConfig.small()), *_inputs(2, seed=5))


@pytest.fixture(scope="module")
def exported(model: MPTFNet, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_torchscript(model, tmp_path_factory.mktemp("export") / "mptf.pt", SensorConfig.nuscenes())


def test_torchscript_file_runs_with_jit_load_alone(model: MPTFNet, exported: Path) -> None:
    extra = {META_NAME: ""}
    scripted = torch.jit.load(str(exported), _extra_files=extra)
    meta = json.loads(extra[META_NAME])
    assert ModelConfig.from_dict(meta["model_config"]) == model.config
    assert SensorConfig.from_dict(meta["sensor"]) == SensorConfig.nuscenes()
    riv, bev = _inputs(2, seed=1)
    with torch.no_grad():
        ref = model(riv, bev)
        out = scripted(riv, bev)
    assert (out - ref).abs().max().item() < 1e-5
    assert (ref[0] - ref[1]).abs().max().item() > 1e-2  # distinct inputs really differ
    assert not list(exported.parent.glob(".*tmp*"))  # atomic write left no temporary file


def test_load_model_numpy_and_torch_inputs(model: MPTFNet, exported: Path) -> None:
    loaded = load_model(exported, "cpu", sensor=SensorConfig.nuscenes())
    assert loaded.sensor == SensorConfig.nuscenes() and loaded.config == model.config
    assert loaded.sha256 == hashlib.sha256(exported.read_bytes()).hexdigest()
    assert loaded.device == torch.device("cpu")
    assert loaded.azimuth_stride == model.azimuth_stride == torch.jit.load(str(exported)).azimuth_stride
    riv, bev = _inputs(3, seed=2)
    with torch.no_grad():
        ref = model(riv, bev).numpy()
    batch = loaded(riv.numpy(), bev.numpy())
    assert batch.shape == (3, 256) and batch.dtype == np.float32
    np.testing.assert_allclose(batch, ref, atol=1e-5)
    single = loaded(riv[1].numpy(), bev[1].numpy())
    assert single.shape == (256,)
    np.testing.assert_allclose(single, ref[1], atol=1e-5)
    np.testing.assert_allclose(loaded(riv, bev), ref, atol=1e-5)  # torch tensors too
    with pytest.raises(ValueError, match="riv must be"):
        loaded(riv[:, :, :16].numpy(), bev[:, :, :16].numpy())


def test_half_file_is_smaller_and_close(model: MPTFNet, exported: Path, tmp_path: Path) -> None:
    half = export_torchscript(model, tmp_path / "half.pt", SensorConfig.nuscenes(), half=True)
    assert half.stat().st_size < 0.7 * exported.stat().st_size
    loaded = load_model(half, "cpu")
    assert loaded.file_dtype == "float16"
    riv, bev = _inputs(2, seed=3)
    with torch.no_grad():
        ref = model(riv, bev).numpy()
    out = loaded(riv.numpy(), bev.numpy())
    assert out.dtype == np.float32
    assert np.abs(out - ref).max() < 2e-2
    assert np.all(np.sum(out * ref, axis=1) > 0.999)


def test_mismatched_sensor_is_refused(exported: Path) -> None:
    with pytest.raises(ValueError, match="fov_up"):
        load_model(exported, "cpu", sensor=SensorConfig.nclt())  # same 32x1056 grid, other beams
    with pytest.raises(ValueError, match="height"):
        load_model(exported, "cpu", sensor=SensorConfig.kitti())
    custom = SensorConfig(name="my_hdl32", height=32, fov_up=10.67, fov_down=-30.67)
    assert load_model(exported, "cpu", sensor=custom).sensor.name == "nuscenes"  # same geometry: accepted


def test_export_refuses_sensor_of_other_shape(model: MPTFNet, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="64x1056"):
        export_torchscript(model, tmp_path / "x.pt", SensorConfig.kitti())
    assert not (tmp_path / "x.pt").exists()


def test_bad_files_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"definitely not a model" * 10)
    with pytest.raises(ValueError, match="not a readable TorchScript"):
        load_model(junk)
    other = tmp_path / "other.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(other))
    with pytest.raises(ValueError, match="not an MPTF model"):
        load_model(other)
    meta_broken = tmp_path / "broken_meta.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(meta_broken), _extra_files={META_NAME: "{not json"})
    with pytest.raises(ValueError, match="broken MPTF metadata"):
        load_model(meta_broken)


def test_truncated_file_is_refused(exported: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.pt"
    cut.write_bytes(exported.read_bytes()[: exported.stat().st_size // 2])
    with pytest.raises(ValueError, match="not a readable TorchScript"):
        load_model(cut)


def test_checkpoint_round_trip(model: MPTFNet, tmp_path: Path) -> None:
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    path = save_checkpoint(tmp_path / "ckpt.pt", model, SensorConfig.nuscenes(), opt, epoch=3, extra={"recall@1": 0.5})
    ckpt = load_checkpoint(path)
    assert set(ckpt) == {"model_config", "sensor", "state_dict", "optimizer", "epoch", "extra"}
    assert ckpt["model_config"] == model.config and ckpt["sensor"] == SensorConfig.nuscenes()
    assert ckpt["epoch"] == 3 and ckpt["extra"] == {"recall@1": 0.5}
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == 1e-5
    again, sensor = model_from_checkpoint(path)
    assert sensor == SensorConfig.nuscenes() and not again.training
    riv, bev = _inputs(1, seed=4)
    with torch.no_grad():
        assert torch.equal(again(riv, bev), model(riv, bev))
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(junk)


def test_mptf_export_command(model: MPTFNet, tmp_path: Path) -> None:
    from mptf_ros.cli.model import register

    app, bench = typer.Typer(), typer.Typer()
    app.add_typer(bench, name="bench")
    register(app, bench)
    ckpt = save_checkpoint(tmp_path / "ckpt.pt", model, SensorConfig.nuscenes())
    out = tmp_path / "models" / "mptf.pt"
    result = CliRunner().invoke(app, ["export", str(ckpt), str(out), "--half"])
    assert result.exit_code == 0, result.output
    assert "fp16" in result.output and out.exists()
    loaded = load_model(out, sensor=SensorConfig.nuscenes())
    riv, bev = _inputs(1, seed=6)
    with torch.no_grad():
        ref = model(riv, bev)[0].numpy()
    assert float(np.dot(loaded(riv[0].numpy(), bev[0].numpy()), ref)) > 0.999
    bad = CliRunner().invoke(app, ["export", str(tmp_path / "nothing.ckpt"), str(out)])
    assert bad.exit_code == 1 and "does not exist" in bad.output


def test_a_file_carries_its_match_threshold(model: MPTFNet, exported: Path, tmp_path: Path) -> None:
    """``mptf export --distance-threshold``: the file's descriptors have their own scale, so
    the back end's default threshold (and localization's widening of it) is the file's; a
    file without one keeps 0.8; a threshold that is not a positive number is refused."""
    from mptf_ros.cli.model import register
    from mptf_ros.descriptors.mptf import MptfDescriptor

    app, bench = typer.Typer(), typer.Typer()
    app.add_typer(bench, name="bench")
    register(app, bench)
    ckpt = save_checkpoint(tmp_path / "ckpt.pt", model, SensorConfig.nuscenes())
    out = tmp_path / "mptf.pt"
    result = CliRunner().invoke(app, ["export", str(ckpt), str(out), "--distance-threshold", "0.6"])
    assert result.exit_code == 0, result.output
    assert load_model(out).distance_threshold == 0.6 and load_model(exported).distance_threshold is None
    assert MptfDescriptor(out, device="cpu").default_distance_threshold == 0.6
    assert MptfDescriptor(exported, device="cpu").default_distance_threshold == 0.8
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="positive"):
            export_torchscript(model, tmp_path / "bad.pt", SensorConfig.nuscenes(), distance_threshold=bad)


def test_two_argument_export_assumes_the_preset_of_the_row_count(tmp_path):
    """The contract calls export_torchscript(model, path): a 32-row model is a nuScenes-preset model,
    a 64-row one a KITTI-preset model; other row counts need the sensor."""
    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript, load_model

    for rows, preset in ((32, "nuscenes"), (64, "kitti")):
        path = export_torchscript(MPTFNet(ModelConfig.small(rows=rows)).eval(), tmp_path / f"m{rows}.pt")
        assert load_model(path, "cpu").sensor == SensorConfig.preset(preset)
    with pytest.raises(ValueError, match="no preset has 16 rows"):
        export_torchscript(MPTFNet(ModelConfig.small(rows=16)).eval(), tmp_path / "m16.pt")


def test_network_weights_of_a_whitened_fp16_file_and_of_a_checkpoint(model: MPTFNet, tmp_path: Path) -> None:
    """The plain network comes back from an exported file (its fp16 weights, whitening left
    out) and from a checkpoint; with the file's whitening put back it gives the file's
    descriptors."""
    from mptf_ros.model import network_weights
    from mptf_ros.training.whitening import whiten_network

    rng = np.random.default_rng(3)
    mean = rng.normal(size=256).astype(np.float32) * 0.05
    proj = (np.eye(256) + 0.3 * rng.normal(size=(256, 256))).astype(np.float32)
    whitened = whiten_network(model, mean, proj).eval()
    path = export_torchscript(whitened, tmp_path / "w.pt", SensorConfig.nuscenes(), half=True)
    state, cfg, sensor = network_weights(path)
    assert cfg == model.config and not cfg.whitening and sensor == SensorConfig.nuscenes()
    assert not any(k.startswith("whiten_") for k in state) and all(v.dtype != torch.float16 for v in state.values())
    ref = model.state_dict()
    assert set(state) == set(ref)
    for k, v in ref.items():  # the file's weights are the fp16 rounding of the network's
        assert torch.equal(state[k], v.half().float() if v.is_floating_point() else v), k
    rebuilt = whiten_network(MPTFNet(cfg), mean, proj)
    rebuilt.load_state_dict({**state, "whiten_mean": torch.as_tensor(mean), "whiten_proj": torch.as_tensor(proj)})
    riv, bev = _inputs(2, seed=8)
    with torch.no_grad():
        assert torch.allclose(rebuilt.eval()(riv, bev), load_model(path).descriptors(riv, bev), atol=1e-3)
    ckpt = save_checkpoint(tmp_path / "c.pt", whitened, SensorConfig.nuscenes())
    state2, cfg2, _ = network_weights(ckpt)
    assert cfg2 == cfg and all(torch.equal(state2[k], v) for k, v in ref.items())
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"nope")
    with pytest.raises(ValueError, match="neither an exported MPTF model file nor an MPTF checkpoint"):
        network_weights(junk)


def test_shipped_model_weights_rebuild_the_file(model: MPTFNet) -> None:
    """Each shipped file's weights and whitening, put into an eager MPTFNet, give the file's
    descriptors (how the shipped models are fine-tuned: mptf train --init-weights)."""
    from mptf_ros.model import network_weights
    from mptf_ros.model.shipped import shipped_models
    from mptf_ros.training.whitening import whiten_network

    files = shipped_models()
    if not files:
        pytest.skip("no shipped model installed")
    for path in files:
        loaded = load_model(path, freeze=False)
        state, cfg, _ = network_weights(path)
        buffers = dict(loaded.module.named_buffers())
        net = whiten_network(MPTFNet(cfg), buffers["whiten_mean"].float().numpy(), buffers["whiten_proj"].float().numpy())
        net.load_state_dict({**state, "whiten_mean": buffers["whiten_mean"].float(), "whiten_proj": buffers["whiten_proj"].float()})
        riv, bev = _inputs(2, rows=cfg.rows, seed=9)
        with torch.no_grad():
            assert torch.allclose(net.eval()(riv, bev), loaded.descriptors(riv, bev), atol=1e-3), path.name
