"""Checkpoints are written whole, sealed with the digests of their files and verified at load: a
flipped byte, a cut file, a config that disagrees with its weights or a missing digest is an error
that names the file; nothing is unpickled; saving never deletes what is not a checkpoint."""

import json
from dataclasses import dataclass

import pytest
import torch
from torch import nn

from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, CheckpointMixin, checkpoint_digest
from cstwm_torchrl.files import DIGESTS, atomic_directory, verify


@dataclass
class TinyConfig:
    width: int = 3


class Tiny(CheckpointMixin, nn.Module):
    config_class = TinyConfig

    def __init__(self, config: TinyConfig):
        super().__init__()
        self.config = config
        self.layer = nn.Linear(config.width, 2)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = Tiny(TinyConfig())
    model.save(tmp_path / "tiny", extra={"step": 1})
    return model, tmp_path / "tiny"


def test_a_saved_checkpoint_loads_the_same_weights_and_is_sealed(saved):
    model, path = saved
    assert sorted(f.name for f in path.iterdir()) == ["config.json", DIGESTS, "model.safetensors"]
    loaded = Tiny.load(path)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    assert not list(path.parent.glob(".tiny.*"))  # no temporary directory left behind


def test_a_flipped_byte_in_the_weights_is_an_error_naming_the_file(saved):
    _, path = saved
    weights = bytearray((path / "model.safetensors").read_bytes())
    weights[-1] ^= 0x01  # one bit of the last float
    (path / "model.safetensors").write_bytes(bytes(weights))
    with pytest.raises(ValueError, match=r"model.safetensors differs from its digest"):
        Tiny.load(path)


def test_an_edited_config_is_an_error(saved):
    _, path = saved
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["width"] = 4
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="config.json differs from its digest"):
        Tiny.load(path)


def test_a_config_that_disagrees_with_its_weights_is_refused_even_when_resealed(saved):
    from cstwm_torchrl.files import seal

    _, path = saved
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["width"] = 4
    (path / "config.json").write_text(json.dumps(meta))
    seal(path)  # someone blessed the edit: the digests pass, the shapes do not
    with pytest.raises(ValueError, match=f"{path}: the weights do not fit the Tiny its config describes"):
        Tiny.load(path)


@pytest.mark.parametrize("name, message", [("model.safetensors", "truncated or not a safetensors file"),
                                           ("config.json", "truncated or not JSON")])
def test_a_cut_file_names_its_path_once_resealed(saved, name, message):
    from cstwm_torchrl.files import seal

    _, path = saved
    data = (path / name).read_bytes()
    (path / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="differs from its digest"):
        Tiny.load(path)
    seal(path)  # past the digests, the reader itself names the file
    with pytest.raises(ValueError, match=f"{path / name} is {message}"):
        Tiny.load(path)


def test_a_checkpoint_without_digests_is_refused_with_the_way_to_seal_it(saved):
    _, path = saved
    (path / DIGESTS).unlink()
    with pytest.raises(FileNotFoundError, match=f"cstwm seal {path}"):
        Tiny.load(path)
    from cstwm_torchrl.cli import main

    assert main(["seal", str(path)]) == 0
    Tiny.load(path)


def test_saving_replaces_a_checkpoint_whole_and_never_deletes_other_files(saved, tmp_path):
    _, path = saved
    (path / "provenance.json").write_text("{}")  # describes the old weights: replaced with them
    torch.manual_seed(1)
    Tiny(TinyConfig()).save(path)
    assert not (path / "provenance.json").exists()
    verify(path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        Tiny(TinyConfig()).save(tmp_path / "results")
    assert (tmp_path / "results" / "notes.txt").read_text() == "mine"


def test_a_save_that_fails_midway_leaves_the_old_checkpoint(saved):
    model, path = saved
    before = {f.name: f.read_bytes() for f in path.iterdir()}
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_directory(path) as tmp:
            (tmp / "model.safetensors").write_bytes(b"half")
            raise RuntimeError("disk full")
    assert {f.name: f.read_bytes() for f in path.iterdir()} == before
    assert not list(path.parent.glob(".tiny.*"))


def test_every_shipped_checkpoint_is_sealed_and_its_digest_excludes_the_seal():
    for directory in sorted(p for p in SHIPPED_CHECKPOINTS.iterdir() if p.is_dir()):
        verify(directory)
    # the digests records carry (checkpoint_digest) are of the files a module loads, not of the seal
    assert checkpoint_digest(SHIPPED_CHECKPOINTS / "cstwm_cpu") == "b9c84b81f40bab6c"


def test_a_codec_whose_config_disagrees_with_its_weights_is_refused(tmp_path):
    from cstwm_torchrl.files import seal
    from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec

    codec = LatentCodec(CodecConfig(image_size=32, block_out_channels=(8, 16), norm_num_groups=4))
    codec.save(tmp_path / "vae")
    LatentCodec.load(tmp_path / "vae")
    meta = json.loads((tmp_path / "vae" / "codec.json").read_text())
    meta["config"]["latent_channels"] = 8
    (tmp_path / "vae" / "codec.json").write_text(json.dumps(meta))
    seal(tmp_path / "vae")
    with pytest.raises(ValueError, match=r"codec.json and the VAE's config.json disagree on latent_channels"):
        LatentCodec.load(tmp_path / "vae")
    vae_config = json.loads((tmp_path / "vae" / "config.json").read_text())
    vae_config["latent_channels"] = 8  # both files agree now; the weights still have 4 latent channels
    (tmp_path / "vae" / "config.json").write_text(json.dumps(vae_config))
    seal(tmp_path / "vae")
    with pytest.raises(ValueError, match="the weights do not fit the AutoencoderKL"):
        LatentCodec.load(tmp_path / "vae")


def test_load_detector_lists_the_valid_names():
    from cstwm_torchrl.data.detectors import load_detector

    with pytest.raises(ValueError, match=r"unknown detector 'lerned': give one of \('learned', 'learned-track', 'learned-reid', 'segmentation'\)"):
        load_detector("lerned")
