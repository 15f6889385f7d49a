"""Training: input caches, mining rules, the triplet loss, one step, resume, and `mptf train`
end to end on a tiny synthetic drive (CPU, small network, a narrow sensor to stay fast)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mptf_ros.datasets.synthetic import read_synthetic  # noqa: E402
from mptf_ros.descriptors.projection import input_views  # noqa: E402
from mptf_ros.model import ModelConfig, MPTFNet, load_checkpoint  # noqa: E402
from mptf_ros.sensors.sensor_config import SensorConfig  # noqa: E402
from mptf_ros.training import (  # noqa: E402
    FramePool,
    InputCache,
    MiningConfig,
    TrainConfig,
    Trainer,
    range_overlap,
)
from mptf_ros.training.losses import triplet_margin_loss  # noqa: E402

#: A narrow nuScenes-like sensor (32 x 128) keeps the network cheap in tests.
NARROW = dataclasses.replace(SensorConfig.nuscenes(), name="narrow", width=128)


def write_tiny_town(root: Path, frames: int = 24, sessions: int = 1, stride: int = 6, seed: int = 3, sensor: SensorConfig = NARROW) -> Path:
    """A few keyframes of a synthetic drive in the `mptf simulate --format kitti` layout, with a
    sensor.yaml for ``sensor``."""
    import yaml

    from mptf_ros.world import Town, simulate_drive, write_kitti

    town = Town.generate(seed)
    for k in range(sessions):
        frs = simulate_drive(town, "nuscenes", frames, session=k, stride=stride, traffic=False)
        out = root / f"session_{k}"
        write_kitti(out, frs, SensorConfig.nuscenes())
        (out / "sensor.yaml").write_text(yaml.safe_dump({"preset": "nuscenes", **sensor.to_dict()}))
    return root


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_town(tmp_path_factory.mktemp("town"), sessions=2)


@pytest.fixture(scope="module")
def tiny_cache(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> InputCache:
    seq = read_synthetic(tiny_root)[0]
    return InputCache.open_or_build(seq, tmp_path_factory.mktemp("cache"), progress=False)


def small_model(seed: int = 0) -> MPTFNet:
    torch.manual_seed(seed)
    return MPTFNet(ModelConfig.small(rows=NARROW.height, width=NARROW.width))


def test_cache_holds_the_projections_and_is_reused(tiny_root: Path, tiny_cache: InputCache, tmp_path: Path) -> None:
    seq = read_synthetic(tiny_root)[0]
    assert len(tiny_cache) == len(seq)
    assert tiny_cache.riv.shape == (len(seq), 2, NARROW.height, NARROW.width)
    assert tiny_cache.bev.shape == (len(seq), 4, NARROW.height, NARROW.width)
    for i in (0, len(seq) - 1):
        c = seq[i]
        riv, bev = input_views(c.xyz, c.intensity, seq.sensor)
        np.testing.assert_allclose(tiny_cache.riv[i].astype(np.float32), riv, atol=1e-3)
        np.testing.assert_allclose(tiny_cache.bev[i].astype(np.float32), bev, atol=1e-3)
    np.testing.assert_allclose(tiny_cache.poses, seq.poses)
    again = InputCache.open_or_build(seq, tiny_cache.folder.parent, progress=False)
    assert again.folder == tiny_cache.folder
    assert (again.folder / "riv.npy").stat().st_mtime_ns == (tiny_cache.folder / "riv.npy").stat().st_mtime_ns
    # Another BEV kind is another cache.
    other = InputCache.open_or_build(seq, tiny_cache.folder.parent, bev="standard", progress=False)
    assert other.folder != tiny_cache.folder and other.bev_kind == "standard"


def test_range_overlap_of_a_scan_with_itself_and_far_away(tiny_root: Path) -> None:
    seq = read_synthetic(tiny_root)[0]
    c0, c1 = seq[0], seq[1]
    p = seq.poses
    assert range_overlap(c0.xyz, c0.xyz, p[0], p[0], NARROW) == pytest.approx(1.0)
    near = range_overlap(c0.xyz, c1.xyz, p[0], p[1], NARROW)
    far_pose = p[1].copy()
    far_pose[:3, 3] += [400.0, 0.0, 0.0]
    far = range_overlap(c0.xyz, c1.xyz, p[0], far_pose, NARROW)
    assert 0.3 < near < 1.0
    assert far < 0.05
    # A wrong pose for the same scan breaks the agreement.
    shifted = p[0].copy()
    shifted[:3, 3] += [5.0, 0.0, 0.0]
    assert range_overlap(c0.xyz, c0.xyz, p[0], shifted, NARROW) < near


def test_frame_pool_rules_match_brute_force(rng: np.random.Generator) -> None:
    n = 120
    pos = np.c_[rng.uniform(0, 60, n), rng.uniform(0, 60, n), np.zeros(n)]
    worlds = (np.arange(n) >= 90).astype(int)
    seqs = np.arange(n) // 30
    stamps = np.arange(n) * 0.1
    cfg = MiningConfig(anchors=4, positives=2, extra_negatives=3, min_gap_s=0.0)
    pool = FramePool(pos, worlds, seqs, stamps, cfg)
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1)
    same_world = worlds[:, None] == worlds[None, :]
    for i in range(n):
        expected = np.flatnonzero((d[i] < 9.0) & same_world[i] & (np.arange(n) != i))
        np.testing.assert_array_equal(pool.positives(i), expected)
    neg = pool.is_negative(np.arange(n), np.arange(n))
    np.testing.assert_array_equal(neg, ~same_world | (d > 18.0))
    batch = pool.sample(np.random.default_rng(0))
    assert batch.pos.shape == (4, 2) and batch.neg_mask.shape == (4, len(batch.frames))
    for a in range(4):
        anchor = batch.frames[batch.anchor[a]]
        for p in batch.pos[a]:
            assert batch.frames[p] in pool.positives(anchor)
        assert not batch.neg_mask[a, batch.anchor[a]]
        for p in batch.pos[a]:
            assert not batch.neg_mask[a, p]


def test_min_gap_keeps_only_other_drives_and_revisits() -> None:
    pos = np.zeros((6, 3))
    pos[:, 0] = [0, 1, 2, 0.5, 1.5, 100]
    seqs = np.array([0, 0, 0, 1, 1, 1])
    stamps = np.array([0.0, 0.1, 10.0, 0.0, 0.1, 0.2])
    pool = FramePool(pos, np.zeros(6, int), seqs, stamps, MiningConfig(anchors=2, min_gap_s=3.0))
    np.testing.assert_array_equal(pool.positives(0), [2, 3, 4])  # not frame 1 (0.1 s later)
    assert len(pool.positives(5)) == 0 and 5 not in pool.anchor_ids


def test_triplet_loss_hand_computed() -> None:
    desc = torch.tensor([[1.0, 0.0], [0.8, 0.6], [1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    anchor = torch.tensor([0])
    pos = torch.tensor([[1, 2]])  # the hardest of the two is frame 1 (frame 2 equals the anchor)
    neg = torch.tensor([[False, False, False, True, True]])
    loss, st = triplet_margin_loss(desc, anchor, pos, neg, margin=0.5)
    d_pos = np.sqrt(0.4)
    # Frame 3 (d = sqrt 2) is outside the margin; frame 4 (d = sqrt 0.8) violates it.
    assert float(loss) == pytest.approx(0.5 + d_pos - np.sqrt(0.8), rel=1e-5)
    assert st.active == 1 and st.d_pos == pytest.approx(d_pos, rel=1e-5)
    loss.backward() if loss.requires_grad else None
    easy, st2 = triplet_margin_loss(desc, anchor, torch.tensor([[2, 2]]), torch.tensor([[False, False, False, True, False]]), margin=0.5)
    assert float(easy) == 0.0 and st2.active == 0


def _trainer(cache: InputCache, out: Path, seed: int = 0, **cfg) -> Trainer:
    tc = TrainConfig(lr=1e-3, seed=seed, **{"steps_per_epoch": 2, **cfg})
    mining = MiningConfig(anchors=2, positives=1, extra_negatives=1)
    return Trainer(small_model(seed), NARROW, [cache], out, tc, mining, device="cpu", progress=False, tensorboard=False)


def test_one_step_lowers_the_loss_on_a_fixed_batch(tiny_cache: InputCache, tmp_path: Path) -> None:
    tr = _trainer(tiny_cache, tmp_path, yaw_augment=False)
    batch, _ = tr.sample()
    tr.model.train()
    with torch.no_grad():
        before, st = tr.loss(batch)
    assert st.active > 0
    tr.train_step(batch)
    with torch.no_grad():
        after, _ = tr.loss(batch)
    assert float(after) < float(before)


def test_checkpoint_resumes_to_the_same_state(tiny_cache: InputCache, tmp_path: Path) -> None:
    a = _trainer(tiny_cache, tmp_path / "a", max_steps=2, epochs=2)
    a.fit()
    assert a.epoch == 1 and a.step == 2
    ckpt = tmp_path / "after_epoch1.pt"
    (tmp_path / "a" / "last.pt").rename(ckpt)
    a.cfg = dataclasses.replace(a.cfg, max_steps=0)
    a.fit()
    b = _trainer(tiny_cache, tmp_path / "b", seed=7, epochs=2)  # other init and seed: resume overrides both
    b.resume(ckpt)
    assert (b.epoch, b.step) == (1, 2)
    b.fit()
    assert (a.epoch, a.step) == (b.epoch, b.step) == (2, 4)
    for (ka, va), (kb, vb) in zip(a.net.state_dict().items(), b.net.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(va, vb, rtol=0, atol=0, msg=ka)
    sa, sb = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    for k in sa:
        torch.testing.assert_close(sa[k]["exp_avg"], sb[k]["exp_avg"], rtol=0, atol=0)
    assert a.scheduler.state_dict() == b.scheduler.state_dict()
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    # A new schedule on resume: this trainer's lr, step and gamma from the resumed epoch on.
    c = _trainer(tiny_cache, tmp_path / "c", epochs=3, lr_step_epochs=1, lr_gamma=0.5)
    c.resume(ckpt, keep_schedule=False)
    assert c.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.5)
    c.scheduler.step()
    assert c.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.25)


def test_mptf_train_runs_end_to_end(tiny_root: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    out = tmp_path / "run"
    args = ["train", "--dataset", "synthetic", "--root", str(tiny_root), "--out", str(out), "--cache", str(tmp_path / "cache"),
            "--model-config", "small", "--epochs", "2", "--steps-per-epoch", "1", "--anchors", "2", "--positives", "1",
            "--extra-negatives", "1", "--lr", "1e-3", "--val-root", str(tiny_root), "--no-progress", "--threads", "2"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["epoch"] == 2 and ckpt["extra"]["step"] == 2
    assert ckpt["sensor"] == NARROW
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["train"]["lr"] == 1e-3 and cfg["model"]["width"] == NARROW.width
    assert list((out / "tb").glob("events.out.tfevents.*")), "no TensorBoard event file"
    history = json.loads(ckpt["extra"]["history"])
    assert len(history) == 2 and all(np.isfinite(h["loss"]) for h in history)
    # Resuming a finished run does nothing more.
    res2 = CliRunner().invoke(app, args + ["--resume", "auto"])
    assert res2.exit_code == 0, res2.output
    assert "resumed from" in res2.output
    assert load_checkpoint(out / "last.pt")["extra"]["step"] == 2


def test_mptf_train_without_positives_says_so_in_one_line(tiny_root: Path, tmp_path: Path) -> None:
    """Data where no frame has a positive (here: a 1 cm positive radius) is the user's data, not a
    crash: one error line, no traceback (mptf train used to raise the ValueError; mptf whiten
    already said so)."""
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    common = ["--dataset", "synthetic", "--root", str(tiny_root), "--cache", str(tmp_path / "cache"), "--no-progress"]
    res = CliRunner().invoke(app, ["train", *common, "--out", str(tmp_path / "run"), "--model-config", "small",
                                   "--pos-radius", "0.01", "--epochs", "1", "--steps-per-epoch", "1", "--threads", "2"])
    assert res.exit_code == 1, res.output
    assert "error: no frame has a positive within pos_radius" in res.output and "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)


def test_mptf_train_starts_from_a_model_files_weights(tiny_root: Path, tmp_path: Path) -> None:
    """--init-weights: training starts from an exported (whitened) file's plain weights, on
    data with twice the file's rows: projected into the file's own grid by default, into the
    data's 64 rows with --geometry (the network does not depend on the rows); a network other
    than the one asked for is refused in one line."""
    import yaml
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.model import export_torchscript
    from mptf_ros.training.whitening import whiten_network

    start = small_model(seed=7).eval()
    dim = start.config.descriptor_dim
    f = export_torchscript(whiten_network(start, np.zeros(dim, np.float32), np.eye(dim, dtype=np.float32)),
                           tmp_path / "start.pt", NARROW)
    rows64 = tmp_path / "town64"
    for k in (0, 1):
        dst = rows64 / f"session_{k}"
        dst.mkdir(parents=True)
        for name in ("velodyne", "poses.txt", "times.txt", "calib.txt"):
            (dst / name).symlink_to(tiny_root / f"session_{k}" / name)
        tall = dataclasses.replace(NARROW, name="narrow64", height=64)
        (dst / "sensor.yaml").write_text(yaml.safe_dump({"preset": "kitti", **tall.to_dict()}))
    for geometry, rows in (([], 32), (["--geometry", str(rows64 / "session_0")], 64)):
        out = tmp_path / f"run{rows}"
        args = ["train", "--dataset", "synthetic", "--root", str(rows64), "--out", str(out), "--cache", str(tmp_path / "cache"),
                "--init-weights", str(f), "--epochs", "1", "--steps-per-epoch", "1", "--anchors", "2", "--positives", "1",
                "--extra-negatives", "1", "--lr", "1e-9", "--no-progress", "--threads", "2"]
        res = CliRunner().invoke(app, args + geometry)
        assert res.exit_code == 0, res.output
        assert f"projection grid {'narrow' if rows == 32 else 'narrow64'} ({rows} x 128" in res.output
        assert f"initial weights from {f}" in res.output
        ckpt = load_checkpoint(out / "last.pt")
        assert ckpt["model_config"] == dataclasses.replace(start.config, rows=rows) and ckpt["extra"]["step"] == 1
        params = dict(start.named_parameters())
        assert all(torch.allclose(ckpt["state_dict"][k], v, atol=1e-6) for k, v in params.items())
        fresh = small_model(seed=0).state_dict()
        assert not all(torch.allclose(ckpt["state_dict"][k], fresh[k]) for k in params)
    res = CliRunner().invoke(app, args + ["--model-config", "small", "--model-arg", "clusters=4"])
    said = re.sub(r"[\s│╭╮╰╯─]+", " ", res.output)  # typer's error box wraps the line
    assert res.exit_code == 2 and "holds another network" in said and "clusters 4 vs 8" in said
    res = CliRunner().invoke(app, args[:-2] + ["--init-weights", str(tmp_path / "none.pt")])
    assert res.exit_code != 0 and "does not exist" in res.output


# ------------------------------------------------------------------ one grid for every sensor
@pytest.fixture(scope="module")
def mixed_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A town whose session 0 is the narrow nuScenes-like sensor and session 1 a KITTI-preset
    drive (64 beams, intensity 0..1) of the same place, as `mptf simulate --first-session` writes."""
    from mptf_ros.world import Town, simulate_drive, write_kitti

    root = write_tiny_town(tmp_path_factory.mktemp("mixed"), sessions=1)
    frs = simulate_drive(Town.generate(3), "kitti", 12, session=0, stride=3, traffic=False)  # the same route
    write_kitti(root / "session_1", frs, SensorConfig.kitti())
    return root


def test_cache_projects_every_sensor_into_the_models_grid(mixed_root: Path, tmp_path: Path) -> None:
    """A KITTI-preset sequence cached for a 32-row model: its views are those of the model's
    grid with KITTI's intensity units (0..1), its own sensor is recorded, the cache key holds
    the grid, and a pool of sensors of one grid (different intensity units) is one pool."""
    from mptf_ros.sensors.sensor_config import beam_geometry, projection_sensor
    from mptf_ros.training import build_pool
    from mptf_ros.training.trainer import TrainingError, trained_sensors

    narrow, kitti = read_synthetic(mixed_root)
    assert (narrow.sensor.name, kitti.sensor.name) == ("narrow", "kitti")
    own = InputCache.open_or_build(kitti, tmp_path, progress=False)
    gridded = InputCache.open_or_build(kitti, tmp_path, progress=False, grid=NARROW)
    assert own.folder != gridded.folder and own.riv.shape[2] == 64
    assert gridded.riv.shape == (len(kitti), 2, NARROW.height, NARROW.width)
    assert gridded.sensor == projection_sensor(NARROW, kitti.sensor) and gridded.sensor.intensity_max == 1.0
    assert gridded.input_sensor == kitti.sensor
    c = kitti[3]
    riv, bev = input_views(c.xyz, c.intensity, gridded.sensor)
    np.testing.assert_allclose(gridded.riv[3].astype(np.float32), riv, atol=1e-3)
    np.testing.assert_allclose(gridded.bev[3].astype(np.float32), bev, atol=1e-3)
    # the intensity channel reads as the same cloud in 0..255 units under the model's own units
    riv255, _ = input_views(c.xyz, c.intensity * 255.0, NARROW)
    assert riv[1].max() > 0.05
    np.testing.assert_allclose(riv[1], riv255[1], atol=1e-5)
    assert InputCache.open_or_build(kitti, tmp_path, progress=False, grid=NARROW).folder == gridded.folder
    base = InputCache.open_or_build(narrow, tmp_path, progress=False, grid=NARROW)
    pool = build_pool([base, gridded], MiningConfig())
    assert len(pool) == len(narrow) + len(kitti)
    assert trained_sensors([base, gridded, gridded]) == [beam_geometry(narrow.sensor), beam_geometry(kitti.sensor)]
    with pytest.raises(TrainingError, match="different grids"):
        build_pool([base, own], MiningConfig())


def test_mptf_train_whiten_export_on_a_town_of_two_sensors(mixed_root: Path, tmp_path: Path) -> None:
    """Training on sessions of different LiDARs (positives across sensors) in the narrow grid;
    the checkpoint, the whitened one and the exported file remember the sensors trained on, and
    evaluation ranks the KITTI-preset queries against the other sensor's database."""
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.model import load_model
    from mptf_ros.model.export import read_trained_sensors

    out = tmp_path / "run"
    cache = str(tmp_path / "cache")
    common = ["--dataset", "synthetic", "--root", str(mixed_root)]
    res = CliRunner().invoke(app, ["train", *common, "--out", str(out), "--cache", cache, "--geometry",
                                   str(mixed_root / "session_0"), "--model-config", "small", "--epochs", "1",
                                   "--steps-per-epoch", "1", "--anchors", "2", "--positives", "1", "--extra-negatives", "1",
                                   "--val-root", str(mixed_root), "--no-progress", "--threads", "2"])
    assert res.exit_code == 0, res.output
    assert "sensors of the data: kitti, narrow" in res.output
    names = [t["name"] for t in json.loads(load_checkpoint(out / "last.pt")["extra"]["trained_sensors"])]
    assert names == ["narrow", "kitti"]
    res = CliRunner().invoke(app, ["whiten", str(out / "last.pt"), *common, "--cache", cache, "--out",
                                   str(out / "white.pt"), "--radius", "9", "--min-gap-s", "0", "--no-progress"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["export", str(out / "white.pt"), str(tmp_path / "m.pt"), "--half"])
    assert res.exit_code == 0 and "serves 2 trained sensors" in res.output, res.output
    trained = read_trained_sensors(tmp_path / "m.pt")
    assert [t["name"] for t in trained] == ["narrow", "kitti"] and trained[1]["beams"] == 64
    model = load_model(tmp_path / "m.pt")
    assert model.trained_sensors == trained and model.sensor == NARROW
    res = CliRunner().invoke(app, ["evaluate", *common, "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path / "ev"),
                                   "--no-plots", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["queries"] > 0
