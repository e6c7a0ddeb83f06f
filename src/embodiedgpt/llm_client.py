"""LLM sampling for EgoCOT / EgoVQA: an OpenAI-compatible chat endpoint or a local transformers model, behind a
disk cache, a request budget, retries and a concurrency limit.

Every sample is keyed by (model, messages, sampling parameters, sample index): a finished request is never paid
for twice, whether the run was interrupted, re-run, or extended with more samples.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from embodiedgpt.fileio import write_text_atomic

Messages = list[dict[str, str]]
RETRY_STATUS = {408, 409, 429, 500, 502, 503, 504}
FINAL_STATUS = {400, 413, 422}  # the request itself is wrong: sending it again can never succeed


class LLMError(RuntimeError):
    """A request that failed for good: the service refused the request itself, or its reply is unusable."""


class LLMUnavailable(LLMError):
    """No reply now, but the same request can succeed later (the service unreachable, overloaded, refusing the key,
    or the run's budget spent): a builder keeps such clips for a rerun instead of rejecting them."""


class RequestBudgetExceeded(LLMUnavailable):
    """The run's request budget is spent; cached samples are still served."""


@dataclass(frozen=True)
class Sampling:
    """The paper's settings: 5 samples at temperature 0.9, top-p 0.95."""

    temperature: float = 0.9
    top_p: float = 0.95
    num_samples: int = 5
    max_tokens: int = 384


class ChatBackend(Protocol):
    model: str

    def complete(self, messages: Messages, sampling: Sampling, sample_index: int) -> str: ...


def user_message(prompt: str) -> Messages:
    return [{"role": "user", "content": prompt}]


class OpenAIChatBackend:
    """POST {base_url}/chat/completions; retries 408/409/429/5xx, timeouts and dropped connections with
    exponential backoff and full jitter, honouring Retry-After."""

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout: float = 60.0,
        max_retries: int = 5,
        backoff: float = 1.0,
        max_backoff: float = 30.0,
        seed: int = 0,
    ) -> None:
        import httpx

        self.model, self.max_retries, self.backoff, self.max_backoff = model, max_retries, backoff, max_backoff
        key = api_key if api_key is not None else os.environ.get("OPENAI_API_KEY", "")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._client = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    def _delay(self, attempt: int, retry_after: str | None) -> float:
        if retry_after:
            try:
                return min(self.max_backoff, float(retry_after))
            except ValueError:
                pass
        with self._lock:
            return self._rng.uniform(0.0, min(self.max_backoff, self.backoff * 2**attempt))

    def complete(self, messages: Messages, sampling: Sampling, sample_index: int) -> str:
        import httpx

        body = {
            "model": self.model,
            "messages": messages,
            "temperature": sampling.temperature,
            "top_p": sampling.top_p,
            "max_tokens": sampling.max_tokens,
            "n": 1,
            "seed": sample_index,
        }
        problem = "no attempt made"
        for attempt in range(self.max_retries + 1):
            retry_after = None
            try:
                response = self._client.post("/chat/completions", json=body)
            except (httpx.TimeoutException, httpx.TransportError) as error:
                problem = f"{type(error).__name__}: {error}"
            else:
                if response.status_code == 200:
                    return _message_text(response)
                problem = f"HTTP {response.status_code}: {response.text[:200]}"
                if response.status_code in FINAL_STATUS:
                    raise LLMError(f"{self.model}: {problem}")
                if response.status_code not in RETRY_STATUS:  # e.g. a refused key: later, not sooner
                    raise LLMUnavailable(f"{self.model}: {problem}")
                retry_after = response.headers.get("retry-after")
            if attempt < self.max_retries:
                time.sleep(self._delay(attempt, retry_after))
        raise LLMUnavailable(f"{self.model}: gave up after {self.max_retries + 1} attempts ({problem})")

    def close(self) -> None:
        self._client.close()


def _message_text(response: Any) -> str:
    try:
        content = response.json()["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError) as error:
        raise LLMError(f"not a chat-completions reply: {response.text[:200]!r}") from error
    if not isinstance(content, str):
        raise LLMError(f"reply content is {type(content).__name__}, not text")
    return content


class LocalChatBackend:
    """A transformers causal LM from a local folder; sample i is drawn with seed i."""

    def __init__(self, path: str | Path, device: str = "cpu") -> None:
        from transformers import AutoModelForCausalLM, AutoTokenizer

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"local LLM folder not found: {path}")
        self.model = path.name
        self.tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=False)
        lm: Any = AutoModelForCausalLM.from_pretrained(path, local_files_only=True, trust_remote_code=False)
        self.lm = lm.to(device).eval()
        self._lock = threading.Lock()  # one generation at a time: the model is not thread-safe

    def complete(self, messages: Messages, sampling: Sampling, sample_index: int) -> str:
        import torch

        if self.tokenizer.chat_template:
            text = self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        else:
            text = "\n".join(m["content"] for m in messages) + "\n"
        inputs = self.tokenizer(text, return_tensors="pt").to(self.lm.device)
        with self._lock, torch.no_grad():
            torch.manual_seed(sample_index)
            out = self.lm.generate(
                **inputs,
                do_sample=True,
                temperature=sampling.temperature,
                top_p=sampling.top_p,
                max_new_tokens=sampling.max_tokens,
                pad_token_id=self.tokenizer.pad_token_id or self.tokenizer.eos_token_id,
            )
        return str(self.tokenizer.decode(out[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True))


class SampleCache:
    """One small JSON file per finished sample under `root`, written atomically."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def key(model: str, messages: Messages, sampling: Sampling, sample_index: int) -> str:
        params = asdict(sampling) | {"num_samples": None}  # more samples later must not miss the first ones
        text = json.dumps([model, messages, params, sample_index], sort_keys=True, ensure_ascii=False)
        return hashlib.sha256(text.encode()).hexdigest()

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> str | None:
        path = self._path(key)
        return json.loads(path.read_text())["text"] if path.is_file() else None

    def put(self, key: str, text: str) -> None:
        path = self._path(key)
        path.parent.mkdir(exist_ok=True)
        write_text_atomic(path, json.dumps({"text": text}, ensure_ascii=False))


class Sampler:
    """`samples(prompts)` -> per prompt, `sampling.num_samples` texts or the error that stopped one."""

    def __init__(
        self,
        backend: ChatBackend,
        cache: SampleCache,
        sampling: Sampling | None = None,
        concurrency: int = 4,
        budget: int | None = None,
    ) -> None:
        if concurrency < 1:
            raise ValueError(f"concurrency {concurrency}: expected at least 1")
        self.backend, self.cache, self.sampling = backend, cache, sampling or Sampling()
        self.concurrency, self.budget = concurrency, budget
        self.requests = 0  # requests sent by this sampler (cache hits are free)
        self.progress = False
        self._lock = threading.Lock()

    def _one(self, messages: Messages, index: int) -> str | LLMError:
        key = self.cache.key(self.backend.model, messages, self.sampling, index)
        cached = self.cache.get(key)
        if cached is not None:
            return cached
        with self._lock:
            if self.budget is not None and self.requests >= self.budget:
                return RequestBudgetExceeded(f"request budget of {self.budget} spent")
            self.requests += 1
        try:
            text = self.backend.complete(messages, self.sampling, index)
        except LLMError as error:
            return error
        self.cache.put(key, text)
        return text

    def samples(self, prompts: Sequence[Messages]) -> list[list[str | LLMError]]:
        jobs = [(p, i) for p in range(len(prompts)) for i in range(self.sampling.num_samples)]
        with ThreadPoolExecutor(self.concurrency) as pool:
            work = pool.map(lambda job: self._one(prompts[job[0]], job[1]), jobs)
            results = list(tqdm(work, total=len(jobs), desc="LLM samples", leave=False, disable=not self.progress))
        n = self.sampling.num_samples
        return [results[p * n : (p + 1) * n] for p in range(len(prompts))]
