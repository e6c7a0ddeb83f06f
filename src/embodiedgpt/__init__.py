"""EmbodiedGPT: vision-language pre-training via embodied chain of thought.

`import embodiedgpt` registers the model with transformers' Auto classes (`embodiedgpt.auto`). A process that
multiprocessing spawned (a simulator worker, a recording job) skips that: it imports this package only to unpickle
its task, and registering would import transformers, some 12 s of a 2-core machine's time in every worker. Such a
worker that opens model folders through the Auto classes calls `embodiedgpt.auto.register()` itself. The three
classes below are imported when first used."""

import importlib
import multiprocessing
import os
from typing import TYPE_CHECKING, Any

# transformers checks the hub for files unless told not to; nothing is ever fetched at run time here.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# MuJoCo picks its GL backend at first import; headless machines need EGL (Mesa software rendering works).
os.environ.setdefault("MUJOCO_GL", "egl")

if TYPE_CHECKING:
    from embodiedgpt.configs import EmbodiedGPTConfig
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
    from embodiedgpt.processing.processor import EmbodiedGPTProcessor

__version__ = "0.1.0"
__all__ = ["EmbodiedGPTConfig", "EmbodiedGPTForConditionalGeneration", "EmbodiedGPTProcessor", "__version__"]
_HOMES = {
    "EmbodiedGPTConfig": "embodiedgpt.configs",
    "EmbodiedGPTForConditionalGeneration": "embodiedgpt.models.embodiedgpt",
    "EmbodiedGPTProcessor": "embodiedgpt.processing.processor",
}


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'embodiedgpt' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value


if multiprocessing.current_process().name == "MainProcess":  # a spawned worker's is set before it imports anything
    from embodiedgpt.auto import register as _register_auto_classes

    _register_auto_classes()  # AutoConfig / AutoModel / AutoProcessor open model folders
