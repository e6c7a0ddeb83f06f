import copy

import numpy as np
import pytest
import torch
from PIL import Image

from embodiedgpt import EmbodiedGPTConfig, EmbodiedGPTProcessor
from embodiedgpt.processing.processor import CLIP_MEAN, CLIP_STD


def test_image_transform_resizes_and_clip_normalises(processor):
    array = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    pixels = processor.preprocess_images(Image.fromarray(array))
    expected = (torch.from_numpy(array).permute(2, 0, 1).float() / 255 - torch.tensor(CLIP_MEAN)[:, None, None]) / (
        torch.tensor(CLIP_STD)[:, None, None]
    )
    torch.testing.assert_close(pixels[0], expected)
    big = processor.preprocess_images([np.zeros((100, 60, 3), np.uint8), torch.ones(3, 50, 50)])
    assert big.shape == (2, 3, 32, 32)
    torch.testing.assert_close(big[1, 0], torch.full((32, 32), (1 - CLIP_MEAN[0]) / CLIP_STD[0]))


def test_video_frames_are_stacked_and_resampled_to_num_frames(processor):
    clip = np.stack([np.full((48, 48, 3), t * 10, np.uint8) for t in range(16)])
    pixels = processor.preprocess_videos([clip])
    assert pixels.shape == (1, 8, 3, 32, 32)
    # keyframes at the centres of 8 equal segments of 16 frames: 1, 3, 5, ...
    values = pixels[0, :, 0, 0, 0] * CLIP_STD[0] + CLIP_MEAN[0]
    torch.testing.assert_close(values, torch.tensor([(2 * i + 1) * 10 / 255 for i in range(8)]))


@pytest.mark.parametrize("bad", [np.zeros((4, 4)), np.zeros((4, 4, 4)), torch.zeros(1, 4, 4), "image.png"])
def test_bad_images_are_named(processor, bad):
    with pytest.raises(ValueError, match="image 0"):
        processor.preprocess_images([bad])


def test_placeholder_expands_to_the_query_tokens(processor):
    inputs = processor("What is here?", images=torch.rand(3, 32, 32))
    ids = inputs["input_ids"][0].tolist()
    image_id = processor.image_token_id
    start = ids.index(image_id)
    assert ids[start : start + 4] == [image_id] * 4 and ids.count(image_id) == 4
    assert inputs["former_input_ids"].shape[0] == 1
    assert processor.former_tokenizer.decode(inputs["former_input_ids"][0], skip_special_tokens=True).strip() == (
        "What is here?"
    )


def test_labels_cover_only_the_answers(processor):
    conversation = [
        {"role": "human", "content": "<image>\nWhat is this?"},
        {"role": "assistant", "content": "A drawer."},
        {"role": "human", "content": "How to open it?"},
        {"role": "assistant", "content": "Pull the handle."},
    ]
    encoded = processor.encode_conversation(conversation, visual="image")
    ids, labels = encoded["input_ids"], encoded["labels"]
    learnt = [i for i, label in zip(ids, labels, strict=True) if label != -100]
    eos = processor.tokenizer.eos_token_id
    expected = (
        processor.tokenizer(" A drawer.", add_special_tokens=False)["input_ids"]
        + [eos]
        + processor.tokenizer(" Pull the handle.", add_special_tokens=False)["input_ids"]
        + [eos]
    )
    assert learnt == expected
    assert all(label == -100 for i, label in zip(ids, labels, strict=True) if i == processor.image_token_id)
    text = processor.tokenizer.decode(ids)
    assert "### Human: <image>" in text and text.count("### Assistant:") == 2


def test_generation_prompt_ends_with_the_assistant_tag(processor):
    inputs = processor(["Hi?", "A longer question here?"])
    assert processor.tokenizer.decode(inputs["input_ids"][0]).endswith("### Assistant:")
    assert inputs["attention_mask"][0, 0] == 0  # left padded for generation
    assert "labels" not in inputs


def test_placeholder_errors(processor):
    with pytest.raises(ValueError, match="2 <image>/<video> placeholders but 1"):
        processor("<image> and <image>", images=torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="1 <image>/<video> placeholders but 0"):
        processor("<image> what?")
    with pytest.raises(ValueError, match="2 images for 1 prompts"):
        processor("what?", images=[torch.rand(3, 32, 32)] * 2)
    with pytest.raises(ValueError, match="message 0 \\(human\\) is empty"):
        processor("   ")
    with pytest.raises(ValueError, match="start with a human message"):
        processor([[{"role": "assistant", "content": "hello"}]])


def test_max_length_error_and_right_truncation(processor):
    long = "open the drawer " * 200
    with pytest.raises(ValueError, match="more than max_length=256"):
        processor(long)
    conversation = [{"role": "human", "content": "Plan it."}, {"role": "assistant", "content": long}]
    encoded = processor.encode_conversation(conversation, visual="image", truncation="right")
    assert len(encoded["input_ids"]) == len(encoded["labels"]) == 256
    with pytest.raises(ValueError, match="cut the visual placeholder"):
        processor.encode_conversation(
            [{"role": "human", "content": long + "<image>"}], visual="image", truncation="right"
        )


def test_decode_cuts_at_stop_strings(processor):
    ids = processor.tokenizer(" Pull the handle.### Human: more", add_special_tokens=False)["input_ids"]
    assert processor.decode(ids) == "Pull the handle."


def test_save_and_load(processor, tmp_path):
    processor.save_pretrained(tmp_path)
    loaded = EmbodiedGPTProcessor.from_pretrained(tmp_path)
    conversation = [{"role": "human", "content": "What?"}, {"role": "assistant", "content": "A cup."}]
    assert loaded.encode_conversation(conversation) == processor.encode_conversation(conversation)
    with pytest.raises(FileNotFoundError, match="not a saved processor"):
        EmbodiedGPTProcessor.from_pretrained(tmp_path / "nothing")


def test_incompatible_config_is_reported(processor):
    config = EmbodiedGPTConfig.from_preset("tiny", former={"num_query_tokens": 8})
    with pytest.raises(ValueError, match="num_query_tokens"):
        processor.check_compatible(config)


def test_tokenizers_without_visual_or_pad_tokens_get_them(tiny_config):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    def bare() -> PreTrainedTokenizerFast:
        vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "a": 3, "b": 4}
        tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
        tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
        return PreTrainedTokenizerFast(tokenizer_object=tokenizer, unk_token="<unk>", bos_token="<s>", eos_token="</s>")

    llm, former = bare(), bare()
    processor = EmbodiedGPTProcessor(llm, former, num_query_tokens=2)
    assert (processor.image_token_id, processor.video_token_id) == (5, 6)  # appended after the existing rows
    assert llm.pad_token == "<unk>" and former.pad_token == "<unk>"
    assert "<image>" not in former.get_vocab()  # the former reads text only


def test_remembered_pieces_give_the_tokenizers_ids_and_follow_a_new_tokenizer(processor, monkeypatch):
    processor = copy.deepcopy(processor)  # the fixture is the session's
    conversation = [{"role": "human", "content": "<image>\nWhat is this?"}, {"role": "assistant", "content": "A cup."}]
    first = processor.encode_conversation(conversation, visual="image")
    tokenizer = processor.tokenizer
    text = processor.prompt_text(conversation, visual="image")
    placeholder = [processor.image_token_id] * processor.num_query_tokens
    pieces = text.removeprefix(tokenizer.bos_token).split("<image>")
    expected = [tokenizer.bos_token_id, *tokenizer(pieces[0], add_special_tokens=False)["input_ids"], *placeholder]
    assert first["input_ids"][: len(expected)] == expected  # the tokenizer's own ids, piece by piece
    monkeypatch.setattr(type(tokenizer), "__call__", _refused)
    assert processor.encode_conversation(conversation, visual="image") == first  # every piece remembered
    monkeypatch.undo()
    other = copy.deepcopy(tokenizer)
    other.add_tokens(["cup."])  # a tokenizer with another vocabulary: nothing remembered of the old one
    processor.tokenizer = other
    assert processor.encode_conversation(conversation, visual="image")["input_ids"] != first["input_ids"]


def _refused(*args, **kwargs):
    raise AssertionError("the tokenizer was called")
