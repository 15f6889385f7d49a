"""Learned whitening: the algebra against its definition, retrieval on vectors whose revisit
noise is anisotropic, the whitened network (yaw invariance, export, checkpoints) and
`mptf whiten` end to end on a tiny synthetic town."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_training import NARROW, small_model, write_tiny_town  # noqa: E402

from mptf_ros.model import export_torchscript, load_checkpoint, load_model, model_from_checkpoint, save_checkpoint  # noqa: E402
from mptf_ros.training import FramePool, MiningConfig  # noqa: E402
from mptf_ros.training.whitening import learn_whitening, whiten_network, whitening_pairs  # noqa: E402


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _places(rng: np.random.Generator, places: int = 300, visits: int = 3, dim: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Unit descriptors of ``places`` places seen ``visits`` times: the revisit noise is large
    along 4 fixed directions (what changes between drives) and small elsewhere."""
    centre = _unit(rng.standard_normal((places, dim)))
    nuisance = np.linalg.qr(rng.standard_normal((dim, dim)))[0][:, :4]
    noise = 0.02 * rng.standard_normal((places, visits, dim)) + 0.6 * rng.standard_normal((places, visits, 4)) @ nuisance.T
    x = _unit(centre[:, None, :] + noise).reshape(places * visits, dim)
    return x, np.repeat(np.arange(places), visits)


def _recall_at_1(db: np.ndarray, q: np.ndarray) -> float:
    d = np.linalg.norm(q[:, None] - db[None], axis=2)
    return float(np.mean(np.argmin(d, axis=1) == np.arange(len(q))))


def test_whitening_maps_same_place_differences_to_identity(rng: np.random.Generator) -> None:
    x, place = _places(rng)
    pairs = np.array([(i, j) for i in range(len(x)) for j in range(i + 1, len(x)) if place[i] == place[j]])
    mean, proj = learn_whitening(x, pairs, shrinkage=0.0)
    np.testing.assert_allclose(mean, x.mean(axis=0), atol=1e-6)
    diff = x[pairs[:, 0]] - x[pairs[:, 1]]
    within = diff.T.astype(np.float64) @ diff / len(diff)
    np.testing.assert_allclose(proj @ within @ proj.T, np.eye(x.shape[1]), atol=1e-3)
    # Rows are ordered by the variance of the whitened descriptors, largest first.
    spread = ((x - mean) @ proj.T).var(axis=0)
    assert np.all(np.diff(spread) <= 1e-6 * spread[0])


def test_whitening_improves_retrieval_across_visits(rng: np.random.Generator) -> None:
    x, place = _places(rng)
    train = place < 200  # learn on 200 places, test on the 100 others
    idx = np.flatnonzero(train)
    pairs = np.array([(a, b) for a in idx for b in idx if a < b and place[a] == place[b]])
    mean, proj = learn_whitening(x[train], pairs, shrinkage=0.01)
    test = x[~train].reshape(100, 3, -1)
    db, q = test[:, 0], test[:, 1]
    white = lambda v: _unit((v - mean) @ proj.T)  # noqa: E731
    before, after = _recall_at_1(db, q), _recall_at_1(white(db), white(q))
    assert before < 0.8 and after > before + 0.15, (before, after)


def test_bad_whitening_inputs_are_refused(rng: np.random.Generator) -> None:
    x = _unit(rng.standard_normal((10, 8)))
    with pytest.raises(ValueError, match="no positive pairs"):
        learn_whitening(x, np.zeros((0, 2), int))
    with pytest.raises(ValueError, match="pair rows"):
        learn_whitening(x, np.array([[0, 10]]))
    with pytest.raises(ValueError, match="shrinkage"):
        learn_whitening(x, np.array([[0, 1]]), shrinkage=-1)


def test_pairs_follow_the_pool_rules() -> None:
    # Two drives along the x axis, 1 m apart in time steps of 1 s.
    pos = np.zeros((20, 3))
    pos[:10, 0] = np.arange(10)
    pos[10:, 0] = np.arange(10) + 0.5
    pool = FramePool(pos, np.zeros(20, int), np.repeat([0, 1], 10), np.tile(np.arange(10.0), 2),
                     MiningConfig(pos_radius=2.0, neg_radius=18.0, min_gap_s=100.0))
    pairs = whitening_pairs(pool, radius=1.0)
    assert len(pairs) and np.all(pairs[:, 0] < pairs[:, 1])
    d = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    assert np.all(d <= 1.0)
    assert np.all((pairs[:, 0] < 10) != (pairs[:, 1] < 10))  # min_gap_s: only the other drive
    assert len(whitening_pairs(pool, radius=1.0, max_pairs=3)) == 3


def test_whitened_network_is_the_linear_map_keeps_yaw_invariance_and_exports(rng: np.random.Generator, tmp_path: Path) -> None:
    net = small_model().eval()
    dim = net.config.descriptor_dim
    mean = (0.05 * rng.standard_normal(dim)).astype(np.float32)
    proj = (np.eye(dim) + 0.3 * rng.standard_normal((dim, dim))).astype(np.float32)
    white = whiten_network(net, mean, proj).eval()
    assert white.config.whitening and not net.config.whitening
    riv = torch.rand(2, 2, NARROW.height, NARROW.width)
    bev = torch.rand(2, 4, NARROW.height, NARROW.width)
    with torch.no_grad():
        base = net(riv, bev).numpy()
        got = white(riv, bev).numpy()
        shift = white.azimuth_stride * 3
        rolled = white(torch.roll(riv, shift, dims=3), torch.roll(bev, shift, dims=3)).numpy()
    np.testing.assert_allclose(got, _unit((base - mean) @ proj.T), atol=1e-5)
    np.testing.assert_allclose(rolled, got, atol=1e-4)
    # Checkpoint and TorchScript round trips carry the whitening; plain checkpoints still load.
    save_checkpoint(tmp_path / "w.pt", white, NARROW)
    back, _ = model_from_checkpoint(tmp_path / "w.pt")
    assert back.config.whitening
    save_checkpoint(tmp_path / "plain.pt", net, NARROW)
    assert "whiten_proj" not in load_checkpoint(tmp_path / "plain.pt")["state_dict"]
    assert not model_from_checkpoint(tmp_path / "plain.pt")[0].config.whitening
    loaded = load_model(export_torchscript(back, tmp_path / "w_model.pt", sensor=NARROW), sensor=NARROW)
    np.testing.assert_allclose(loaded(riv.numpy(), bev.numpy()), got, atol=1e-5)


def test_mptf_whiten_end_to_end(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    root = write_tiny_town(tmp_path / "town", frames=24, sessions=2)
    ckpt = tmp_path / "plain.pt"
    save_checkpoint(ckpt, small_model(), NARROW)
    out = tmp_path / "white.pt"
    args = ["whiten", str(ckpt), "--root", str(root), "--cache", str(tmp_path / "cache"), "--out", str(out),
            "--radius", "6", "--no-progress", "--threads", "2"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "same-place pairs" in res.output
    white, sensor = model_from_checkpoint(out)
    assert white.config.whitening and sensor == NARROW
    assert not torch.allclose(white.whiten_proj, torch.eye(white.config.descriptor_dim))
    # A whitened checkpoint or an exported (whitened) file is whitened anew from its plain
    # network: the same data give the same whitening, not one on top of the other.
    exported = export_torchscript(white, tmp_path / "white_model.pt", sensor=NARROW)
    for source in (out, exported):
        again = tmp_path / f"again_{source.stem}.pt"
        res = CliRunner().invoke(app, ["whiten", str(source), *args[2:6], "--out", str(again), *args[8:]])
        assert res.exit_code == 0, res.output
        redone, _ = model_from_checkpoint(again)
        torch.testing.assert_close(redone.whiten_proj, white.whiten_proj, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(redone.whiten_mean, white.whiten_mean, atol=1e-5, rtol=1e-5)
