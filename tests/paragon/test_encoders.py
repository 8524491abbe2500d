import numpy as np
import pytest
import torch

from paragon.encoders import (
    CLIPTextEncoder,
    CLIPVisionEncoder,
    CropCNN,
    MiniLMTextEncoder,
    crop_boxes,
    make_text_encoder,
    make_vision_encoder,
    tiny_random_clip,
)
from paragon.parsing import parse_many
from tests.paragon.factories import small_config

TEXTS = ["put the plate to the left of the silver mug", "move teh mug rigth of plate pls", "put  it  there"]


@pytest.fixture(scope="module")
def minilm():
    return MiniLMTextEncoder()


@pytest.fixture(scope="module")
def tiny_clip_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny-clip")
    tiny_random_clip(save_to=path)
    return path


def test_minilm_gives_one_vector_per_spacy_token(minilm, nlp):
    parses = parse_many(TEXTS, nlp)
    vectors = minilm.encode(parses)
    assert minilm.dim == 384 and minilm.encoder_id.startswith("minilm:")
    for p, v in zip(parses, vectors):
        assert v.shape == (len(p), 384) and v.dtype == torch.float32
    assert vectors[1].abs().sum(dim=-1).min() > 0  # "teh", "rigth" are pooled sub-words, not zeros
    # contextual: the same word differs across sentences; per-sentence output is batch independent
    assert not torch.allclose(vectors[0][2], vectors[1][4])
    alone = minilm.encode(parses[:1])[0]
    torch.testing.assert_close(alone, vectors[0], atol=1e-5, rtol=1e-5)


def test_minilm_pools_subwords_by_character_overlap(minilm, nlp):
    (p,) = parse_many(["teh mug"], nlp)
    enc = minilm.tokenizer(["teh mug"], return_tensors="pt")
    hidden = minilm.model(**enc).last_hidden_state[0]  # [CLS] te ##h mug [SEP]
    assert minilm.tokenizer.convert_ids_to_tokens(enc["input_ids"][0])[1:4] == ["te", "##h", "mug"]
    (v,) = minilm.encode([p])
    torch.testing.assert_close(v[0], hidden[1:3].mean(dim=0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(v[1], hidden[3], atol=1e-5, rtol=1e-5)


def test_make_text_encoder_checks_the_dimension():
    with pytest.raises(ValueError, match="word_dim"):
        make_text_encoder(small_config(word_dim=24))


def test_tiny_clip_text_and_vision_from_a_directory(tiny_clip_dir, nlp):
    parses = parse_many(TEXTS[:2], nlp)
    text = CLIPTextEncoder.from_pretrained(tiny_clip_dir)
    vectors = text.encode(parses)
    assert [v.shape for v in vectors] == [(len(p), text.dim) for p in parses]
    mug = [i for i, t in enumerate(parses[0].tokens) if t == "mug"][0]
    torch.testing.assert_close(vectors[0][mug], vectors[1][parses[1].tokens.index("mug")])  # per-token
    vision = CLIPVisionEncoder.from_pretrained(tiny_clip_dir)
    feats = vision.encode(torch.rand(5, 3, 20, 20))
    assert feats.shape == (5, vision.dim) and torch.isfinite(feats).all()
    config = small_config(text_encoder="clip", vision_encoder="clip", clip_name_or_path=str(tiny_clip_dir))
    assert make_text_encoder(config.replace(word_dim=32)).dim == 32
    assert make_vision_encoder(config.replace(visual_dim=32)).dim == 32
    assert make_vision_encoder(small_config()) is None  # crop_cnn is trained inside the model


def test_encoder_ids_follow_the_weights():
    a, tok = tiny_random_clip(seed=0)
    b, _ = tiny_random_clip(seed=0)
    c, _ = tiny_random_clip(seed=1)
    ids = [CLIPTextEncoder(m, tok, name="tiny").encoder_id for m in (a, b, c)]
    assert ids[0] == ids[1] != ids[2]
    assert CLIPVisionEncoder(a, name="tiny").encoder_id != ids[0]


def test_crop_boxes_pads_squares_and_resizes():
    image = np.zeros((40, 60, 3), dtype=np.uint8)
    image[10:20, 30:50] = 255  # a white 20 x 10 box
    crops = crop_boxes(image, np.array([[30, 10, 50, 20], [55, 35, 70, 45]]), pad=2, size=12)
    assert crops.shape == (2, 3, 12, 12) and crops.dtype == torch.float32
    assert 0 <= crops.min() and crops.max() <= 1
    # square of side 24 around the box: the box fills the middle rows, full width minus the pad
    assert crops[0, :, 6, 6].min() > 0.9 and crops[0, :, 0, 6].max() < 0.1
    assert crops[1].max() < 0.1  # off the white box, partly outside the image (black fill)
    same = crop_boxes(torch.from_numpy(image).permute(2, 0, 1).float() / 255, [[30, 10, 50, 20]], pad=2, size=12)
    torch.testing.assert_close(same[0], crops[0])


def test_crop_cnn_shapes_and_per_sample_normalisation():
    config = small_config()
    cnn = CropCNN(config)
    crops = torch.rand(2, 5, 3, config.crop_size, config.crop_size)
    out = cnn(crops)
    assert out.shape == (2, 5, config.visual_dim)
    torch.testing.assert_close(cnn(crops[0, :2]), out[0, :2], atol=1e-6, rtol=1e-5)
