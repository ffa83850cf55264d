"""The multimodal LLM library shared by the MPM and MCM servers.

A LLaVA model (`transformers.LlavaForConditionalGeneration`: vision tower, projector, causal LM)
either built small from configs and trained here (`cpu` preset) or loaded from a user's
LLaVA-1.5 checkpoint and fine-tuned with LoRA (`paper` preset). Everything is saved with
`save_pretrained` (safetensors + JSON), so a small model loads exactly like a real checkpoint.

Modules import torch/transformers at their top: import them inside commands, not at CLI start.
"""
