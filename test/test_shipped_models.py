"""Which shipped model a replay runs: one universal file that serves every preset within the
envelope of the sensors it was trained on (a tiny stand-in in a models folder of its own),
files of one geometry each as before (a tiny nuScenes-preset and a tiny KITTI-preset file),
and the real shipped file when it is installed."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from mptf_ros.model import shipped as shipped_module  # noqa: E402
from mptf_ros.config import RecognizerConfig  # noqa: E402
from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript, load_model  # noqa: E402
from mptf_ros.sensors.sensor_config import SensorConfig  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("models")
    for rows, name, preset in ((32, "mptf_synthetic.pt", "nuscenes"), (64, "mptf_synthetic_kitti.pt", "kitti")):
        torch.manual_seed(rows)
        export_torchscript(MPTFNet(ModelConfig.small(rows=rows)).eval(), folder / name, SensorConfig.preset(preset), half=True)
    return folder


def test_the_model_that_fits_the_sensor_is_picked(tiny_models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mptf_ros.model.shipped import shipped_model_for

    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [tiny_models])
    assert shipped_model_for(None).name == "mptf_synthetic.pt"
    for preset, name in (("nuscenes", "mptf_synthetic.pt"), ("hdl32e", "mptf_synthetic.pt"),
                         ("kitti", "mptf_synthetic_kitti.pt"), ("hdl64e", "mptf_synthetic_kitti.pt")):
        assert shipped_model_for(SensorConfig.preset(preset)).name == name, preset
    from mptf_ros.model.export import ModelFileError

    with pytest.raises(ModelFileError, match="no shipped model fits sensor vlp16") as err:
        shipped_model_for(SensorConfig.preset("vlp16"))
    assert "mptf train" in str(err.value) and "model_path" in str(err.value) and "scan_context" in str(err.value)


def test_the_universal_file_serves_every_preset_and_refuses_the_rest(universal_models: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """One file for every preset (the PandarXT-32 and NCLT it was not trained on too, inside its
    envelope); a geometry outside is refused in one line naming the sensor, the file and what to
    do; with one shipped file the node builds its recognizer at start (no sensor needed first)."""
    from mptf_ros.descriptors import needs_sensor
    from mptf_ros.model.export import ModelFileError
    from mptf_ros.model.shipped import shipped_model_for
    from mptf_ros.sensors.sensor_config import SENSOR_PRESETS

    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [universal_models])
    for preset in SENSOR_PRESETS:
        assert shipped_model_for(SensorConfig.preset(preset)).name == "mptf_synthetic.pt", preset
    dome = SensorConfig(name="dome128", height=128, fov_up=90.0, fov_down=0.0)
    with pytest.raises(ModelFileError) as err:
        shipped_model_for(dome)
    text = str(err.value)
    assert text.startswith("no shipped model fits sensor dome128: model mptf_synthetic.pt was trained for 16-128 beams")
    assert "\n" not in text and "mptf train" in text and "model_path" in text and "scan_context" in text
    assert not needs_sensor(RecognizerConfig())


def test_replay_of_a_kitti_preset_bag_without_a_sensor_runs_the_kitti_model(
        tiny_models: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from mptf_ros.replay import replay
    from mptf_ros.world import Town, simulate_drive, write_rosbag

    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [tiny_models])
    frames = simulate_drive(Town.generate(11), "kitti", frames=3, stride=5, traffic=False)
    bag = write_rosbag(tmp_path / "bag", frames, "kitti")
    cfg = RecognizerConfig(verification={"icp": False}, device="cpu")
    assert cfg.sensor == "auto" and cfg.descriptor == "mptf" and not cfg.model_path
    summary = replay(bag, cfg, tmp_path / "out", progress=False).summary
    kitti_file = load_model(tiny_models / "mptf_synthetic_kitti.pt")
    assert summary["sensor"] == "kitti" and summary["projection_geometry"] == "kitti"
    assert summary["model_sha256"] == kitti_file.sha256 and summary["keyframes"] == 3


def test_replay_of_a_kitti_preset_bag_runs_the_universal_file_in_its_grid(
        universal_models: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from mptf_ros.replay import replay
    from mptf_ros.world import Town, simulate_drive, write_rosbag

    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [universal_models])
    frames = simulate_drive(Town.generate(11), "kitti", frames=3, stride=5, traffic=False)
    bag = write_rosbag(tmp_path / "bag", frames, "kitti")
    summary = replay(bag, RecognizerConfig(verification={"icp": False}, device="cpu"), tmp_path / "out", progress=False).summary
    assert summary["sensor"] == "kitti" and summary["projection_geometry"] == "nuscenes"
    assert summary["model_sha256"] == load_model(universal_models / "mptf_synthetic.pt").sha256
    assert summary["keyframes"] == 3


def test_each_shipped_file_serves_its_preset() -> None:
    """The real files: models/mptf_synthetic.pt for the nuScenes preset (32 rows) and
    models/mptf_synthetic_kitti.pt for the KITTI preset (64 rows), each under 25 MB."""
    from mptf_ros.model.shipped import shipped_model_for, shipped_models

    files = {p.name: p for p in shipped_models()}
    if "mptf_synthetic_kitti.pt" not in files or "mptf_synthetic.pt" not in files:
        pytest.skip(f"the shipped models are not installed (found {sorted(files)})")
    for name, preset, rows in (("mptf_synthetic.pt", "nuscenes", 32), ("mptf_synthetic_kitti.pt", "kitti", 64)):
        path = files[name]
        assert path.stat().st_size < 25 * 2**20, name
        model = load_model(path, sensor=SensorConfig.preset(preset))
        assert model.config.rows == rows and model.config.whitening and model.file_dtype == "float16"
        assert shipped_model_for(SensorConfig.preset(preset)) == path


def test_the_shipped_files_carry_the_match_thresholds_the_parameter_table_names() -> None:
    """Each shipped file's own distance threshold (chosen on validation drives, models/README.md)
    is the one the distance_threshold parameter's description promises users."""
    import dataclasses

    from mptf_ros.config import RecognizerConfig
    from mptf_ros.model.shipped import shipped_models

    files = {p.name: p for p in shipped_models()}
    if "mptf_synthetic_kitti.pt" not in files or "mptf_synthetic.pt" not in files:
        pytest.skip(f"the shipped models are not installed (found {sorted(files)})")
    said = next(f.metadata["help"] for f in dataclasses.fields(RecognizerConfig) if f.name == "distance_threshold")
    for name, threshold, words in (("mptf_synthetic.pt", 1.0, "1.0 for the shipped nuScenes file"),
                                   ("mptf_synthetic_kitti.pt", 1.1, "1.1 for the KITTI one")):
        assert load_model(files[name]).distance_threshold == pytest.approx(threshold), name
        assert words in said


def test_a_validated_sidecar_serves_its_presets_for_that_file_only(tiny_models: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """A file of one geometry serves the envelope of the presets its ``.validated.json`` lists,
    while the file has the sha256 the sidecar names; a broken sidecar is one line."""
    import hashlib
    import json
    import shutil

    from mptf_ros.model.export import VALIDATED_SUFFIX, ModelFileError
    from mptf_ros.model.shipped import shipped_model_for

    folder = tmp_path / "models"
    folder.mkdir()
    model = folder / "mptf_synthetic.pt"
    shutil.copy(tiny_models / "mptf_synthetic.pt", model)
    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [folder])
    vlp16 = SensorConfig.preset("vlp16")
    with pytest.raises(ModelFileError, match="does not fit"):
        shipped_model_for(vlp16)
    side = folder / ("mptf_synthetic.pt" + VALIDATED_SUFFIX)
    sha = hashlib.sha256(model.read_bytes()).hexdigest()
    side.write_text(json.dumps({"model_sha256": sha, "sensors": ["nuscenes", "vlp16", "os1_64"]}))
    assert shipped_model_for(vlp16) == model
    assert load_model(model).trained_sensors is not None  # the descriptor projects into the model's grid
    with pytest.raises(ModelFileError, match="trained for 16-64 beams"):
        shipped_model_for(SensorConfig.preset("os2_64"))  # outside the envelope: refused
    shutil.copy(tiny_models / "mptf_synthetic_kitti.pt", model)  # another file in its place
    with pytest.raises(ModelFileError):
        shipped_model_for(vlp16)
    side.write_text("{not json")
    with pytest.raises(ModelFileError, match="not a list of validated sensors"):
        shipped_model_for(SensorConfig.preset("nuscenes"))


def test_the_shipped_sidecar_names_the_shipped_file() -> None:
    """Replacing the shipped file without validating it again would silently narrow what it serves."""
    import hashlib
    import json

    from mptf_ros.model.export import VALIDATED_SUFFIX

    model = Path(__file__).resolve().parents[1] / "models" / "mptf_synthetic.pt"
    side = model.with_name(model.name + VALIDATED_SUFFIX)
    if not model.is_file():
        pytest.skip("the shipped model is not in this checkout")
    assert json.loads(side.read_text())["model_sha256"] == hashlib.sha256(model.read_bytes()).hexdigest()
