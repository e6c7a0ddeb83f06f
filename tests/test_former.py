import torch

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.models.embodied_former import EmbodiedFormer


def make_former() -> EmbodiedFormer:
    torch.manual_seed(0)
    return EmbodiedFormer(EmbodiedGPTConfig.from_preset("tiny").former, visual_hidden_size=32).eval()


def test_query_outputs_with_and_without_text():
    former = make_former()
    visual = torch.randn(2, 17, 32)
    text = torch.randint(6, 100, (2, 5))
    assert former(visual).shape == (2, 4, 32)
    assert former(visual, text).shape == (2, 4, 32)
    assert not torch.allclose(former(visual), former(visual, text))


def test_output_is_the_query_positions_of_the_instruction_aware_qformer():
    former = make_former()
    visual = torch.randn(1, 17, 32)
    text = torch.randint(6, 100, (1, 5))
    full = former.qformer(
        input_ids=text,
        attention_mask=torch.ones(1, 9, dtype=torch.long),
        query_embeds=former.query_tokens,
        encoder_hidden_states=visual,
    ).last_hidden_state
    assert full.shape == (1, 9, 32)
    torch.testing.assert_close(former(visual, text), full[:, :4])


def test_padding_in_the_text_is_masked():
    former = make_former()
    visual = torch.randn(1, 17, 32)
    text = torch.randint(6, 100, (1, 5))
    padded = torch.cat([text, torch.zeros(1, 3, dtype=torch.long)], dim=1)
    mask = torch.tensor([[1] * 5 + [0] * 3])
    torch.testing.assert_close(former(visual, padded, mask), former(visual, text), atol=1e-5, rtol=1e-5)


def test_queries_read_the_visual_tokens():
    former = make_former()
    assert not torch.allclose(former(torch.randn(1, 17, 32)), former(torch.randn(1, 17, 32)))
