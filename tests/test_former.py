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


def test_the_last_layers_text_feed_forward_is_skipped_and_changes_no_query():
    former = make_former()
    visual, text = torch.randn(2, 17, 32), torch.randint(6, 100, (2, 5))
    last = former.qformer.encoder.layer[-1]
    calls = {"text": 0, "query": 0}
    last.intermediate.register_forward_hook(lambda *_: calls.__setitem__("text", calls["text"] + 1))
    last.intermediate_query.register_forward_hook(lambda *_: calls.__setitem__("query", calls["query"] + 1))
    queries = former(visual, text)
    assert calls == {"text": 0, "query": 1}
    assert "feed_forward_chunk" not in vars(last)  # transformers' own method again
    mask = torch.ones(2, 9, dtype=torch.long)
    full = former.qformer(
        input_ids=text,
        attention_mask=mask,
        query_embeds=former.query_tokens.expand(2, -1, -1),
        encoder_hidden_states=visual,
    ).last_hidden_state
    assert calls == {"text": 1, "query": 2}
    assert torch.equal(queries, full[:, :4])  # bit for bit: the skipped work feeds no query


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
