"""The mptf descriptor's device path (mptf_ros.descriptors.device): torch views and the network on one
device, reduced precision only within tolerance, and the fall-back to the CPU on a device
failure. On the CPU the same pipeline runs with device_pipeline=True; CUDA-marked tests run it
on the GPU and skip without one."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from conftest import REAL_SCANS

from mptf_ros.bench.model import calibrate_batchnorm, project
from mptf_ros.descriptors.device import PRECISION_TOLERANCE, DeviceError, DeviceInputs, DevicePipeline, warmup_cloud
from mptf_ros.descriptors.mptf import MptfDescriptor
from mptf_ros.descriptors.projection import rotate_z
from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
from mptf_ros.sensors.pointcloud import Cloud, load_scan
from mptf_ros.sensors.sensor_config import SensorConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")
requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

SENSOR = SensorConfig.nuscenes()


def _clouds() -> list[Cloud]:
    clouds = [warmup_cloud(20_000, seed=s) for s in (1, 2)]
    clouds.append(Cloud(rotate_z(clouds[0].xyz, 0.7), clouds[0].intensity))
    if REAL_SCANS["nuscenes"].exists():
        clouds.append(load_scan(REAL_SCANS["nuscenes"], "nuscenes"))
    return clouds


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    """A small network whose BatchNorm statistics come from real-looking inputs, so different
    clouds get different descriptors (a raw random network maps all to nearly one)."""
    torch.manual_seed(0)
    net = MPTFNet(ModelConfig.small()).eval()
    views = [project(c.xyz, c.intensity, SENSOR) for c in _clouds()[:3]]
    calibrate_batchnorm(net, torch.from_numpy(np.stack([v[0] for v in views])), torch.from_numpy(np.stack([v[1] for v in views])))
    return export_torchscript(net, tmp_path_factory.mktemp("model") / "small.pt", SENSOR)


def test_cpu_backend_keeps_the_numpy_path(model_path):
    descriptor = MptfDescriptor(model_path, device="cpu")
    assert descriptor._device_path is None
    riv, bev, sig = descriptor.project(_clouds()[0])
    assert isinstance(riv, np.ndarray) and isinstance(bev, np.ndarray) and sig.dtype == np.uint8


def test_device_pipeline_gives_the_numpy_path_descriptor(model_path):
    numpy_path = MptfDescriptor(model_path, device="cpu")
    torch_path = MptfDescriptor(model_path, device="cpu", device_pipeline=True)
    assert torch_path._device_path is not None
    descriptors = []
    for cloud in _clouds():
        inputs = torch_path.project(cloud)
        assert isinstance(inputs, DeviceInputs)
        d, s = torch_path.embed(inputs)
        d_ref, s_ref = numpy_path.describe(cloud)
        assert d.dtype == np.float32 and d.shape == (256,) and s.dtype == np.uint8 and s.shape == s_ref.shape
        assert np.linalg.norm(d - d_ref) < 1e-5
        assert np.abs(s.astype(int) - s_ref).max() <= 1
        descriptors.append(d)
    # The comparison means something: different clouds are far apart next to 1e-5.
    assert np.linalg.norm(descriptors[0] - descriptors[1]) > 1e-2


def test_reduced_precision_only_within_tolerance(model_path, caplog):
    model = MptfDescriptor(model_path, device="cpu").model
    loose = DevicePipeline(model, 360, precision="bf16", tolerance=1.0)
    assert loose.precision == "bf16" and 0.0 < loose.precision_error <= 1.0
    fp32 = DevicePipeline(model, 360)
    cloud = _clouds()[1]
    d16, d32 = loose.embed(loose.project(cloud))[0], fp32.embed(fp32.project(cloud))[0]
    assert np.linalg.norm(d16 - d32) > 0.0  # bf16 really ran (8 mantissa bits: far on this tiny net)
    with caplog.at_level(logging.WARNING, logger="mptf_ros.descriptors.device"):
        strict = DevicePipeline(model, 360, precision="bf16", tolerance=0.0)
    assert strict.precision == "fp32" and strict.precision_error > 0.0
    assert [r.levelname for r in caplog.records] == ["WARNING"] and "running fp32" in caplog.records[0].message
    np.testing.assert_array_equal(strict.embed(strict.project(cloud))[0], d32)
    with pytest.raises(ValueError, match="precision must be one of"):
        DevicePipeline(model, 360, precision="int8")
    assert PRECISION_TOLERANCE == 0.01  # the README quotes it


def test_a_failing_reduced_precision_runs_fp32_on_the_device(model_path, caplog, monkeypatch):
    import mptf_ros.descriptors.device as device

    real = device.precision_mode

    def no_half_kernels(precision, device_type):  # e.g. an old GPU without fp16 kernels
        if precision != "fp32":
            raise RuntimeError("CUDA error: no kernel image is available for execution on the device")
        return real(precision, device_type)

    monkeypatch.setattr(device, "precision_mode", no_half_kernels)
    model = MptfDescriptor(model_path, device="cpu").model
    with caplog.at_level(logging.WARNING, logger="mptf_ros.descriptors.device"):
        pipeline = DevicePipeline(model, 360, precision="fp16")
    assert pipeline.precision == "fp32"
    (record,) = caplog.records
    assert "fp16 failed on the warm-up cloud" in record.getMessage() and "running fp32" in record.getMessage()
    assert pipeline.embed(pipeline.project(_clouds()[0]))[0].shape == (256,)


def _errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


def test_network_failure_falls_back_to_the_cpu_once(model_path, caplog):
    reference = MptfDescriptor(model_path, device="cpu")
    descriptor = MptfDescriptor(model_path, device="cpu", device_pipeline=True)
    cloud, other = _clouds()[:2]
    inputs = descriptor.project(cloud)
    inputs.riv = inputs.riv.double()  # a real error inside the TorchScript network (float64 input)
    with caplog.at_level(logging.ERROR, logger="mptf_ros.descriptors.mptf"):
        d, s = descriptor.embed(inputs)
        d2, _ = descriptor.describe(other)
    (line,) = _errors(caplog)
    assert "network failed" in line and "running on the CPU from now on" in line and "\n" not in line
    assert descriptor._device_path is None and descriptor.device == "cpu"
    # This keyframe and the next come from the CPU path, as the numpy descriptor gives them.
    np.testing.assert_allclose(d, reference.describe(cloud)[0], atol=1e-6)
    np.testing.assert_array_equal(s, reference.describe(cloud)[1])
    np.testing.assert_allclose(d2, reference.describe(other)[0], atol=1e-6)
    assert isinstance(descriptor.project(cloud), tuple)


def test_out_of_memory_in_the_projection_falls_back_to_the_cpu(model_path, caplog, monkeypatch):
    import mptf_ros.descriptors.device as device

    reference = MptfDescriptor(model_path, device="cpu")
    descriptor = MptfDescriptor(model_path, device="cpu", device_pipeline=True)

    def out_of_memory(*args, **kwargs):  # what torch raises when the device is full
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB\nmore detail")

    monkeypatch.setattr(device, "input_views_torch", out_of_memory)
    cloud = _clouds()[0]
    with caplog.at_level(logging.ERROR, logger="mptf_ros.descriptors.mptf"):
        d, _ = descriptor.describe(cloud)
        descriptor.describe(cloud)
    (line,) = _errors(caplog)
    assert "OutOfMemoryError: CUDA out of memory. Tried to allocate 2.00 GiB" in line and "more detail" not in line
    np.testing.assert_allclose(d, reference.describe(cloud)[0], atol=1e-6)


def test_failure_during_warm_up_starts_on_the_cpu(model_path, caplog, monkeypatch):
    import mptf_ros.descriptors.device as device

    def failing(*args, **kwargs):
        raise RuntimeError("CUDA error: an illegal memory access was encountered")

    monkeypatch.setattr(device, "azimuth_signature_torch", failing)
    with caplog.at_level(logging.ERROR, logger="mptf_ros.descriptors.mptf"):
        descriptor = MptfDescriptor(model_path, device="cpu", device_pipeline=True)
    (line,) = _errors(caplog)
    assert "warm-up: projection failed: RuntimeError: CUDA error: an illegal memory access" in line
    assert descriptor._device_path is None and isinstance(descriptor.project(_clouds()[0]), tuple)


# ----------------------------------------------------------------------------- CUDA


@pytest.mark.cuda
@requires_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_cuda_backend_runs_the_device_pipeline(model_path, precision):
    reference = MptfDescriptor(model_path, device="cpu")
    descriptor = MptfDescriptor(model_path, device="cuda", precision=precision)
    path = descriptor._device_path
    assert path is not None and path.device.type == "cuda"
    assert path.precision in (precision, "fp32")
    for cloud in _clouds():
        inputs = descriptor.project(cloud)
        assert inputs.riv.is_cuda and inputs.bev.is_cuda
        d, s = descriptor.embed(inputs)
        d_ref, s_ref = reference.describe(cloud)
        limit = 1e-4 if path.precision == "fp32" else PRECISION_TOLERANCE * 2
        assert np.linalg.norm(d - d_ref) < limit, path.precision
        assert np.abs(s.astype(int) - s_ref).max() <= 1


@pytest.mark.cuda
@requires_cuda
def test_cuda_out_of_memory_is_one_device_error():
    from mptf_ros.descriptors.device import _device_errors

    with pytest.raises(DeviceError, match="OutOfMemoryError") as info, _device_errors("allocation"):
        torch.empty(1 << 48, dtype=torch.uint8, device="cuda")  # 256 TiB
    assert "\n" not in str(info.value)
