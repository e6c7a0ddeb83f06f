"""EmbodiedGPT: vision-language pre-training via embodied chain of thought."""

import os

# transformers checks the hub for files unless told not to; nothing is ever fetched at run time here.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# MuJoCo picks its GL backend at first import; headless machines need EGL (Mesa software rendering works).
os.environ.setdefault("MUJOCO_GL", "egl")

from embodiedgpt.auto import register as _register_auto_classes
from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import EmbodiedGPTProcessor

_register_auto_classes()  # AutoConfig / AutoModel / AutoProcessor open model folders

__version__ = "0.1.0"
__all__ = ["EmbodiedGPTConfig", "EmbodiedGPTForConditionalGeneration", "EmbodiedGPTProcessor", "__version__"]
