"""The processor's prompt as a Jinja chat template, so that `tokenizer.apply_chat_template` (and anything built
on it: transformers pipelines, vLLM-style servers, lerobot's processors) writes exactly the text the processor
tokenises: the system prompt, "### Human: ...\n### Assistant:" turns, answers closed by the end token.

Messages take OpenAI's / transformers' roles (`system`, `user`, `assistant`); content is a string, or a list of
parts in transformers' multimodal layout (`{"type": "text", "text": ...}`, `{"type": "image"}`, `{"type":
"video"}`), the parts joined by new lines with `<image>` / `<video>` where the picture stands."""

from __future__ import annotations

import json

from embodiedgpt.processing.tokenizers import IMAGE, VIDEO

TEMPLATE = """\
{%- set ns = namespace(system=DEFAULT_SYSTEM, turns=messages) -%}
{%- if messages and messages[0]['role'] == 'system' -%}
  {%- set ns.system = messages[0]['content'] if messages[0]['content'] is string
      else (messages[0]['content'] | map(attribute='text') | join('\\n')) -%}
  {%- set ns.turns = messages[1:] -%}
{%- endif -%}
{{- bos_token ~ ns.system ~ '\\n' -}}
{%- for message in ns.turns -%}
  {%- if message['content'] is string -%}
    {%- set text = message['content'] -%}
  {%- else -%}
    {%- set parts = namespace(items=[]) -%}
    {%- for part in message['content'] -%}
      {%- if part['type'] == 'image' or part['type'] == 'image_url' -%}
        {%- set parts.items = parts.items + [IMAGE] -%}
      {%- elif part['type'] == 'video' -%}
        {%- set parts.items = parts.items + [VIDEO] -%}
      {%- elif part['type'] == 'text' -%}
        {%- set parts.items = parts.items + [part['text']] -%}
      {%- endif -%}
    {%- endfor -%}
    {%- set text = parts.items | join('\\n') -%}
  {%- endif -%}
  {%- if message['role'] == 'user' -%}
    {%- if loop.last and not add_generation_prompt -%}
      {{- '### Human: ' ~ (text | trim) ~ '\\n' -}}
    {%- else -%}
      {{- '### Human: ' ~ (text | trim) ~ '\\n### Assistant:' -}}
    {%- endif -%}
  {%- elif message['role'] == 'assistant' -%}
    {{- ' ' ~ (text | trim) ~ eos_token ~ '\\n' -}}
  {%- else -%}
    {{- raise_exception("role " ~ message['role'] ~ ": expected system (first), user or assistant") -}}
  {%- endif -%}
{%- endfor -%}
"""


def chat_template(system_prompt: str) -> str:
    """The template with `system_prompt` as the default system message (a leading `system` message replaces it)."""
    constants = {"DEFAULT_SYSTEM": system_prompt, "IMAGE": IMAGE, "VIDEO": VIDEO}
    header = "".join(f"{{%- set {name} = {json.dumps(value)} -%}}\n" for name, value in constants.items())
    return header + TEMPLATE
