"""Second cleaning (section 3.4): the ensemble similarity E(V, T) = mean over the keyframes of cos(y_T, y_I),
with a CLIP model from a local folder (transformers `CLIPModel` layout). bf16 autocast on CPU where it is faster."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from embodiedgpt.processing.processor import CLIP_MEAN, CLIP_STD


class ClipScorer:
    def __init__(self, path: str | Path, batch_size: int = 32, bf16: bool = False) -> None:
        from transformers import AutoTokenizer, CLIPModel

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"CLIP folder not found: {path}")
        self.model = CLIPModel.from_pretrained(path, local_files_only=True).eval()
        self.tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=False)
        self.image_size = int(self.model.config.vision_config.image_size)
        self.max_length = int(self.model.config.text_config.max_position_embeddings)
        self.batch_size, self.bf16 = batch_size, bf16
        self.name = path.name

    def _pixels(self, frames: np.ndarray) -> torch.Tensor:
        """(K, 3, H, W) uint8 -> normalised (K, 3, S, S)."""
        x = torch.from_numpy(np.ascontiguousarray(frames)).float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear")
        mean, std = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), torch.tensor(CLIP_STD).view(1, 3, 1, 1)
        return (x - mean) / std

    @torch.no_grad()
    def scores(self, frames: np.ndarray, texts: Sequence[str]) -> list[float]:
        """E(V, T) for each text against the clip's keyframes `frames` (K, 3, H, W) uint8."""
        if frames.ndim != 4 or frames.shape[1] != 3:
            raise ValueError(f"keyframes have shape {frames.shape}: expected (K, 3, H, W)")
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            image = _tensor(self.model.get_image_features(pixel_values=self._pixels(frames)))
            tokens = self.tokenizer(
                list(texts), padding=True, truncation=True, max_length=self.max_length, return_tensors="pt"
            )
            text = torch.cat(
                [
                    _tensor(
                        self.model.get_text_features(
                            input_ids=tokens["input_ids"][i : i + self.batch_size],
                            attention_mask=tokens["attention_mask"][i : i + self.batch_size],
                        )
                    )
                    for i in range(0, len(texts), self.batch_size)
                ]
            )
        image = torch.nn.functional.normalize(image.float(), dim=-1)
        text = torch.nn.functional.normalize(text.float(), dim=-1)
        return (text @ image.T).mean(dim=1).tolist()  # cosine per keyframe, averaged over the keyframes


def _tensor(features: object) -> torch.Tensor:
    """transformers 5 may return a model output with `pooler_output` instead of a bare tensor."""
    if isinstance(features, torch.Tensor):
        return features
    return getattr(features, "pooler_output")  # noqa: B009
