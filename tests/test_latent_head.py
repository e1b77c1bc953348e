"""The separately trained latent evidence head: shapes, errors, save/load, and a training run that must learn."""

import pytest
import torch

from cstwm_torchrl.world_model.latent_head import LatentEvidenceHead, LatentHeadConfig

TINY = LatentHeadConfig(latent_channels=4, latent_size=8, channels=(8, 16, 16), hidden=16)


def test_shapes_range_and_errors():
    head = LatentEvidenceHead(TINY).eval()
    reading = head(torch.randn(5, 4, 8, 8))
    assert reading.shape == (5, 2) and (reading >= 0).all() and (reading <= 1).all()
    with pytest.raises(ValueError, match=r"\[B, 4, 8, 8\]"):
        head(torch.randn(5, 4, 16, 16))
    with pytest.raises(ValueError, match="floating point"):
        head(torch.zeros(5, 4, 8, 8, dtype=torch.long))
    with pytest.raises(ValueError, match="latent_size"):
        LatentHeadConfig(latent_size=2, channels=(8, 8, 8))


def test_the_shipped_head_reads_the_shipped_codec_latents():
    import json

    from cstwm_torchrl.data.datasets import trained_families
    from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec
    from cstwm_torchrl.world_model.latent_head import SHIPPED_LATENT_HEAD

    head = LatentEvidenceHead.load(SHIPPED_LATENT_HEAD).eval()
    c, h, w = LatentCodec.load(SHIPPED_CODEC).config.latent_shape
    assert head.config.latent_shape == (c, h, w)
    assert head(torch.zeros(2, c, h, w)).shape == (2, 2)
    provenance = json.loads((SHIPPED_LATENT_HEAD / "provenance.json").read_text())
    assert provenance["val"]["auroc_visibility"] > 0.95 and "--latents vae_cpu" in provenance["command"]
    assert trained_families(SHIPPED_LATENT_HEAD) == ["apartment", "hall"]


def test_save_load_round_trip(tmp_path):
    head = LatentEvidenceHead(TINY).eval()
    head.save(tmp_path / "head", extra={"note": "test"})
    loaded = LatentEvidenceHead.load(tmp_path / "head")
    z = torch.randn(3, 4, 8, 8)
    assert loaded.config == head.config and torch.equal(loaded(z), head(z))
    with pytest.raises(ValueError, match="LatentEvidenceHead"):
        from cstwm_torchrl.baselines.reactive import ReactivePolicy

        ReactivePolicy.load(tmp_path / "head")


def _synthetic(n, seed):
    """Latents whose first channel's mean says whether the target is seen (H_vis 1, sqrt area 0.4) or not (0, 0)."""
    g = torch.Generator().manual_seed(seed)
    seen = torch.rand(n, generator=g) < 0.5
    z = torch.randn(n, 4, 8, 8, generator=g)
    z[seen, 0] += 3.0
    target = torch.stack([seen.float(), 0.4 * seen.float()], dim=-1)
    return z, target


def test_training_learns_a_latent_signal(recipe):
    z, y = _synthetic(512, 0)
    vz, vy = _synthetic(256, 1)
    head, history = recipe("train_latent_head").train(z, y, vz, vy, TINY, epochs=8, batch_size=32, lr=1e-2, seed=0,
                                                      progress=False)
    best = min(history, key=lambda h: h["loss"])
    assert len(history) == 8 and best["auroc_visibility"] > 0.95 and best["mae_sqrt_area"] < 0.1, best
    assert recipe("train_latent_head").evaluate(head, vz, vy) == {k: v for k, v in best.items() if k != "epoch"}
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        recipe("train_latent_head").train(z, y * 2, vz, vy, TINY, 1, 64, 1e-3, 0, progress=False)


# --------------------------------------------------------------------------- the clearance head
def test_clearance_head_outputs_metres_and_a_bounded_offset_and_loads_as_itself(tmp_path):
    from cstwm_torchrl.world_model.latent_head import LatentClearanceHead

    head = LatentClearanceHead(TINY).eval()
    reading = head(5 * torch.randn(6, 4, 8, 8))
    assert reading.shape == (6, 2) and (reading[:, 1].abs() <= 1).all()
    head.save(tmp_path / "clearance")
    assert torch.equal(LatentClearanceHead.load(tmp_path / "clearance")(torch.ones(1, 4, 8, 8)),
                       head(torch.ones(1, 4, 8, 8)))
    with pytest.raises(ValueError, match="not a LatentEvidenceHead"):  # the two heads never load as each other
        LatentEvidenceHead.load(tmp_path / "clearance")


def test_the_shipped_clearance_head_and_its_val_figures():
    import json

    from cstwm_torchrl.data.datasets import trained_families
    from cstwm_torchrl.world_model.latent_head import SHIPPED_CLEARANCE_HEAD, LatentClearanceHead

    head = LatentClearanceHead.load(SHIPPED_CLEARANCE_HEAD)
    assert head(torch.zeros(2, *head.config.latent_shape)).shape == (2, 2)
    provenance = json.loads((SHIPPED_CLEARANCE_HEAD / "provenance.json").read_text())
    for figures in (provenance["val"], provenance["val_imagined"]):  # better than chance at telling contacts
        assert figures["auroc_contact"] > 0.7 and figures["mae_clearance"] < 0.3 and figures["contact_rows"] > 50
    assert trained_families(SHIPPED_CLEARANCE_HEAD) == ["apartment", "hall"]


def test_clearance_training_learns_a_latent_signal_and_flips_the_offset(recipe):
    train_clearance = recipe("train_clearance_head")

    def synthetic(n, seed):  # channel 0 says how near a wall is, channel 1's left/right balance where the target is
        g = torch.Generator().manual_seed(seed)
        clearance, offset = torch.rand(n, generator=g), 2 * torch.rand(n, generator=g) - 1
        z = 0.3 * torch.randn(n, 4, 8, 8, generator=g)
        z[:, 0] += 3 * clearance[:, None, None]
        z[:, 1, :, :4] += 2 * offset[:, None, None]
        z[:, 1, :, 4:] -= 2 * offset[:, None, None]
        return z, torch.stack([clearance, offset, torch.ones(n)], 1)

    z, y = synthetic(512, 0)
    vz, vy = synthetic(256, 1)
    flipped_z, flipped_y = train_clearance.augment(z, y, torch.Generator().manual_seed(0), noise=0.0)
    flips = (flipped_y[:, 1] != y[:, 1])
    assert 0.3 < flips.float().mean() < 0.7 and torch.equal(flipped_y[flips, 1], -y[flips, 1])
    assert torch.equal(flipped_y[:, 0], y[:, 0])  # a mirrored view is as far from the walls
    head, history = train_clearance.train(z, y, vz, vy, TINY, epochs=8, batch_size=32, lr=1e-2, seed=0, progress=False)
    best = min(history, key=lambda h: h["loss"])
    assert best["mae_clearance"] < 0.1 and best["mae_offset_visible"] < 0.2, best
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        train_clearance.train(z, y[:, :2], vz, vy, TINY, 1, 64, 1e-3, 0, progress=False)
