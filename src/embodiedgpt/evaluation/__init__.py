"""The evaluation suite (section 4, Table 1, appendix C): captioning, VQA and planning metrics, and the
five-criterion quality study with human rating sheets or an LLM judge. Each evaluation writes per-item results
(JSON), a Markdown table and, where several models are compared, a bar chart."""
