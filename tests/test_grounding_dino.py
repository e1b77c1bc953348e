"""GroundingDINO through transformers: a tiny randomly initialised model of the same class, saved to a
local directory with its processor, read back by :class:`GroundingDinoDetector` and run with the real
pre- and post-processing on rendered frames of the task."""

import numpy as np
import pytest
import torch

transformers = pytest.importorskip("transformers")

from cstwm_torchrl.data.detectors import GroundingDinoDetector, load_detector  # noqa: E402

VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "humanoid", "person"]


@pytest.fixture(scope="module")
def tiny_grounding_dino(tmp_path_factory):
    """A GroundingDINO of a few hundred thousand parameters (Swin + BERT), as ``save_pretrained`` writes it."""
    from transformers import (BertConfig, BertTokenizerFast, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoProcessor, SwinConfig)
    from transformers.models.grounding_dino.image_processing_pil_grounding_dino import GroundingDinoImageProcessorPil

    path = tmp_path_factory.mktemp("grounding_dino")
    tokenizer = BertTokenizerFast(vocab={t: i for i, t in enumerate(VOCAB)}, do_lower_case=True)
    processor = GroundingDinoProcessor(image_processor=GroundingDinoImageProcessorPil(), tokenizer=tokenizer)
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=7,
                                   out_features=["stage2", "stage3", "stage4"]),
        text_config=BertConfig(vocab_size=len(VOCAB), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                               intermediate_size=32, max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
        encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=10, max_text_len=16)
    torch.manual_seed(0)
    GroundingDinoForObjectDetection(config).save_pretrained(path)
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def frames(make_task):
    env = make_task(scene_family="apartment", split="val", image_size=64, num_distractors=1)
    obs, _ = env.reset(seed=0)
    first = obs["rgb"][0].cpu()
    obs, *_ = env.step(np.array([0.3, 0.0, 0.5], dtype=np.float32))
    return torch.stack([first, obs["rgb"][0].cpu()])


def test_grounding_dino_reads_the_top_box_with_the_papers_settings(tiny_grounding_dino, frames):
    detector = GroundingDinoDetector(tiny_grounding_dino, box_threshold=0.0, text_threshold=0.0)
    assert (detector.prompt, detector.input_size) == ("humanoid.", 800)
    assert GroundingDinoDetector(tiny_grounding_dino).box_threshold == 0.20
    inputs = detector.processor(images=list(frames.numpy()), text=["humanoid."] * 2, return_tensors="pt",
                                size={"height": 800, "width": 800})
    assert tuple(inputs["pixel_values"].shape) == (2, 3, 800, 800)
    assert detector.processor.tokenizer.convert_ids_to_tokens(inputs["input_ids"][0]) == [
        "[CLS]", "humanoid", ".", "[SEP]"]
    evidence, box = detector.detect(frames)
    assert evidence.shape == (2, 2) and box.shape == (2, 4)
    # the top box is the query whose best prompt-token probability is highest
    with torch.no_grad():
        logits = detector.model(**inputs).logits  # [B, queries, max_text_len], masked tokens at -inf
    torch.testing.assert_close(evidence[:, 0], logits.sigmoid().amax(dim=(1, 2)))
    assert ((box >= 0) & (box <= 1)).all()
    torch.testing.assert_close(evidence[:, 1], (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]))
    # nothing passes a threshold of 1: no box, H = (0, 0)
    evidence, box = GroundingDinoDetector(tiny_grounding_dino, box_threshold=1.0).detect(frames)
    assert (evidence == 0).all() and (box == -1).all()


def test_grounding_dino_is_loaded_by_name_and_never_downloads(tiny_grounding_dino, tmp_path):
    assert isinstance(load_detector(f"grounding-dino:{tiny_grounding_dino}"), GroundingDinoDetector)
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        GroundingDinoDetector(tmp_path / "IDEA-Research" / "grounding-dino-base")
    with pytest.raises(ValueError, match="box_threshold"):
        GroundingDinoDetector(tiny_grounding_dino, box_threshold=1.5)
