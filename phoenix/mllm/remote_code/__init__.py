"""The code shipped inside Phoenix checkpoints for stock transformers (`trust_remote_code=True`).

Every file listed in `SHIPPED_FILES` is copied next to config.json by
`phoenix.mllm.hf_export`; none of them may import `phoenix` (a stock process has no Phoenix),
only each other by relative import. Phoenix itself imports the same modules from here, so the
code in a checkpoint is the code that trained it.
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
SHIPPED_FILES = ("modeling_phoenix_llava.py", "image_processing_phoenix_llava.py")

_MODULE = "modeling_phoenix_llava"
_MODEL = f"{_MODULE}.PhoenixLlavaForConditionalGeneration"
# config.json's `auto_map`: AutoConfig, and the Auto classes transformers 5 loads a LLaVA with
# (AutoModelForVision2Seq is gone from transformers 5; AutoModelForMultimodalLM is its class for
# any multimodal LM). `transformers serve` uses neither for a model type it does not know: it
# instantiates config.json's `architectures` by name (see phoenix.mllm.hf_export).
AUTO_MAP = {
    "AutoConfig": f"{_MODULE}.PhoenixLlavaConfig",
    "AutoModelForImageTextToText": _MODEL,
    "AutoModelForMultimodalLM": _MODEL,
}

# The image processor's `auto_map` (in processor_config.json and preprocessor_config.json).
IMAGE_PROCESSOR_CLASS = "PhoenixLlavaImageProcessor"
IMAGE_PROCESSOR_AUTO_MAP = {"AutoImageProcessor": f"image_processing_phoenix_llava.{IMAGE_PROCESSOR_CLASS}"}


def shipped_paths() -> list[Path]:
    return [HERE / name for name in SHIPPED_FILES]
