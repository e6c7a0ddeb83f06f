"""The tokenizer's chat template writes exactly the processor's prompt: multi-turn, with a system message, with an
image or a video given as a placeholder in the text or as a part, with and without the generation prompt."""

from __future__ import annotations

import pytest
from transformers import AutoTokenizer

from embodiedgpt.processing.processor import Message

CONVERSATIONS = [
    ([Message("human", "What is on the table?")], None),
    ([Message("human", "<image>\nWhat is on the table?")], "image"),
    (
        [
            Message("human", "<video>\nWhat happens?"),
            Message("assistant", "C opens the drawer."),
            Message("human", "And then?"),
        ],
        "video",
    ),
    ([Message("human", "Plan it."), Message("assistant", "Step 1: reach.")], None),
]


def _as_openai(conversation: list[Message], visual: str | None, as_parts: bool) -> list[dict]:
    messages = []
    for message in conversation:
        role = "user" if message.role == "human" else "assistant"
        text = message.content
        if as_parts and visual and text.startswith(f"<{visual}>\n"):
            parts = [{"type": visual}, {"type": "text", "text": text.removeprefix(f"<{visual}>\n")}]
            messages.append({"role": role, "content": parts})
        else:
            messages.append({"role": role, "content": text})
    return messages


@pytest.mark.parametrize("as_parts", [False, True])
@pytest.mark.parametrize(("conversation", "visual"), CONVERSATIONS)
@pytest.mark.parametrize("generation", [True, False])
def test_apply_chat_template_is_the_processors_prompt(processor, conversation, visual, as_parts, generation):
    if generation and conversation[-1].role == "assistant":
        pytest.skip("a generation prompt follows a human turn")
    expected = processor.prompt_text(conversation, visual=visual, add_generation_prompt=generation)
    messages = _as_openai(conversation, visual, as_parts)
    written = processor.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=generation)
    assert written == expected
    assert expected.startswith(processor.tokenizer.bos_token + processor.system_prompt + "\n### Human: ")


def test_the_template_text_tokenises_to_the_processors_ids_and_survives_saving(processor, tmp_path):
    conversation = [Message("human", "<image>\nWhat is it?"), Message("assistant", "A cup."), Message("human", "x")]
    ids = processor.encode_conversation(conversation, visual="image", add_generation_prompt=True)["input_ids"]
    processor.tokenizer.save_pretrained(tmp_path / "tokenizer")
    reloaded = AutoTokenizer.from_pretrained(tmp_path / "tokenizer")
    text = reloaded.apply_chat_template(
        _as_openai(conversation, "image", True), tokenize=False, add_generation_prompt=True
    )
    assert text == processor.prompt_text(conversation, visual="image", add_generation_prompt=True)
    body = text.removeprefix(processor.tokenizer.bos_token).replace(processor.tokenizer.eos_token, "")
    eos = processor.tokenizer.eos_token_id
    assert [t for t in ids if t != eos] == [processor.tokenizer.bos_token_id, *processor._tokens(body)]


def test_a_system_message_replaces_the_default_and_other_roles_are_refused(processor):
    messages = [{"role": "system", "content": "Be brief."}, {"role": "user", "content": "hi"}]
    text = processor.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    assert text == f"{processor.tokenizer.bos_token}Be brief.\n### Human: hi\n### Assistant:"
    with pytest.raises(Exception, match="role tool: expected system"):
        processor.tokenizer.apply_chat_template([{"role": "tool", "content": "x"}], tokenize=False)
