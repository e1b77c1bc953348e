"""The latent codec: presets, the sd-vae-ft-ema configuration from a local directory, save/load, the VAE recipe."""

import json

import pytest
import torch

from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec


def test_cpu_codec_shapes_round_trip_and_errors(tmp_path):
    torch.manual_seed(0)
    codec = LatentCodec(CodecConfig.preset("cpu")).eval()
    images = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        z = codec.encode(images)
        views = codec.decode(z)
    assert z.shape == (3, 4, 16, 16) and codec.config.latent_shape == (4, 16, 16)
    assert views.shape == (3, 64, 64, 3) and views.dtype == torch.uint8
    codec.with_scaling_factor(0.5)
    codec.save(tmp_path / "vae")
    loaded = LatentCodec.load(tmp_path / "vae")
    assert loaded.config == codec.config and loaded.vae.config.scaling_factor == 0.5
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode(images), codec.encode(images), rtol=0, atol=0)
        torch.testing.assert_close(codec.encode(images), z * 0.5)   # the scaling factor scales Z
    with pytest.raises(ValueError, match=r"uint8 \[B, 64, 64, 3\]"):
        codec.encode(images.float())
    with pytest.raises(ValueError, match=r"latents must be \[B, 4, 16, 16\]"):
        codec.decode(torch.zeros(1, 4, 8, 8))
    with pytest.raises(ValueError, match="must divide"):
        CodecConfig(block_out_channels=(12, 24), norm_num_groups=8)
    with pytest.raises(ValueError, match="codec preset"):
        CodecConfig.preset("large")


def test_paper_codec_is_sd_vae_ft_ema_from_a_local_directory(tmp_path):
    """A randomly initialised AutoencoderKL of sd-vae-ft-ema's configuration, saved and read back."""
    from diffusers import AutoencoderKL

    paper = CodecConfig.preset("paper")
    vae = AutoencoderKL(down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                        block_out_channels=(128, 256, 512, 512), layers_per_block=2, latent_channels=4,
                        norm_num_groups=32, sample_size=256, scaling_factor=0.18215)
    assert sum(p.numel() for p in vae.parameters()) == pytest.approx(83.65e6, rel=0.01)  # sd-vae-ft-ema's size
    vae.save_pretrained(tmp_path / "sd-vae-ft-ema")
    codec = LatentCodec.from_pretrained(tmp_path / "sd-vae-ft-ema")
    assert codec.config == paper and codec.config.latent_shape == (4, 28, 28)
    with torch.no_grad():
        z = codec.encode(torch.zeros(1, 224, 224, 3, dtype=torch.uint8))
    assert z.shape == (1, 4, 28, 28)
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        LatentCodec.from_pretrained(tmp_path / "stabilityai" / "sd-vae-ft-ema")


def test_vae_recipe_end_to_end(tmp_path, recipe, tiny_data):
    out = tmp_path / "vae"
    provenance = recipe("train_vae").main(["--train", str(tiny_data / "train"), "--val", str(tiny_data / "val"),
                                           "--steps", "3", "--batch-size", "4", "--val-every", "2", "--out", str(out)])
    assert [h["step"] for h in provenance["history"]] == [2, 3]
    codec = LatentCodec.load(out)
    assert codec.config.image_size == 32 and codec.config.scaling_factor == provenance["scaling_factor"]
    assert json.loads((out / "provenance.json").read_text()) == provenance
    assert provenance["val"]["psnr"] > 0
