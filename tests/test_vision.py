import pytest
import torch
from transformers import Blip2VisionModel

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.models.vision import VisionEncoder, hf_vision_config


@pytest.fixture
def vision() -> VisionEncoder:
    torch.manual_seed(0)
    return VisionEncoder(EmbodiedGPTConfig.from_preset("tiny").vision).eval()


def test_image_and_video_token_shapes(vision):
    image = torch.randn(2, 3, 32, 32)
    video = torch.randn(2, 8, 3, 32, 32)
    assert vision(image).shape == (2, 17, 32)  # 16 patches + CLS
    assert vision(video).shape == (2, 4 * 17, 32)  # 4 temporal slots of 17 tokens
    assert vision.num_tokens() == 17 and vision.num_tokens(8) == 68


def test_image_features_equal_blip2_vision_model_with_the_same_weights(vision):
    reference = Blip2VisionModel(hf_vision_config(vision.config)).eval()
    reference.load_state_dict(vision.vit.state_dict())
    image = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(vision(image), reference(pixel_values=image).last_hidden_state)


def test_inflated_conv3d_reproduces_the_2d_patch_embedding(vision):
    frame = torch.randn(1, 3, 32, 32)
    clip = frame.unsqueeze(1).expand(1, 8, 3, 32, 32)
    patches_2d = vision.vit.embeddings.patch_embedding(frame).flatten(2).transpose(1, 2)  # (1, P, D)
    patches_3d = vision.video_patch_embedding.patches(clip)  # (1, 4, P, D)
    for slot in range(4):
        torch.testing.assert_close(patches_3d[:, slot], patches_2d, atol=1e-5, rtol=1e-5)


def test_static_clip_gives_the_image_tokens_at_every_temporal_slot(vision):
    image = torch.randn(1, 3, 32, 32)
    clip = image.unsqueeze(1).repeat(1, 8, 1, 1, 1)
    image_tokens = vision(image)
    video_tokens = vision(clip).view(1, 4, 17, -1)
    for slot in range(4):
        torch.testing.assert_close(video_tokens[:, slot], image_tokens, atol=1e-5, rtol=1e-4)


def test_video_differs_from_image_once_frames_move(vision):
    clip = torch.randn(1, 8, 3, 32, 32)
    tokens = vision(clip).view(1, 4, 17, -1)
    assert not torch.allclose(tokens[:, 0], tokens[:, 1], atol=1e-3)


def test_feature_layer_option_takes_raw_hidden_state_of_that_layer():
    config = EmbodiedGPTConfig.from_preset("tiny", vision={"feature_layer": 1}).vision
    torch.manual_seed(0)
    encoder = VisionEncoder(config).eval()
    image = torch.randn(1, 3, 32, 32)
    expected = encoder.vit.encoder.layers[0](encoder.vit.embeddings(image))
    torch.testing.assert_close(encoder(image), expected)


@pytest.mark.parametrize(
    "shape",
    [(1, 3, 64, 64), (1, 1, 32, 32), (1, 7, 3, 32, 32), (1, 10, 3, 32, 32), (3, 32, 32), (1, 8, 3, 16, 16)],
)
def test_wrong_pixel_shapes_are_named(vision, shape):
    with pytest.raises(ValueError, match=r"pixel tensor has shape"):
        vision(torch.randn(*shape))


def test_half_precision_frozen_encoder():
    config = EmbodiedGPTConfig.from_preset("tiny", vision={"dtype": "bfloat16"})
    from embodiedgpt import EmbodiedGPTForConditionalGeneration

    model = EmbodiedGPTForConditionalGeneration(config)
    assert model.vision.dtype == torch.bfloat16
    assert all(not p.requires_grad for p in model.vision.parameters())
    tokens = model.encode_visual(torch.randn(1, 3, 32, 32))
    assert tokens.dtype == torch.bfloat16
    assert model.query(tokens).dtype == torch.float32  # the former casts the tokens to its own precision
