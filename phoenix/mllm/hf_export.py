"""What stock Hugging Face tooling needs in a Phoenix checkpoint, written next to `save_pretrained`'s files.

- A `LlavaProcessor` (processor_config.json, chat_template.jinja, the tokenizer and the image
  processor): a stock client's chat request becomes exactly our prompt, BOS +
  `USER: <image>\\n{question} ASSISTANT:` with the one `<image>` expanded into one placeholder per
  vision feature (`patch_size`, the CLS token as `num_additional_image_tokens`, and the config's
  `vision_feature_select_strategy`: the count `image_token_count` gives), and an image processor
  that crops, resizes and normalises as `ImageTransform` does.
- For a tower with a convolutional stem: the code in `phoenix.mllm.remote_code`, copied into the
  directory, and config.json's `auto_map` pointing at it. The image processor is then the shipped
  `PhoenixLlavaImageProcessor` (pixel values equal to ours for any frame; its `auto_map` is in
  processor_config.json and preprocessor_config.json). config.json keeps `architectures` at the
  stock `LlavaForConditionalGeneration`: `transformers serve` instantiates the class of that name
  from `transformers` itself (and tells a vision-language model by it), after reading the config
  through `AutoConfig`, which has imported the shipped module and so registered the tower's type.
- A plain CLIP tower is a stock LLaVA: no code shipped, LLaVA's own image processor (equal to ours
  for square frames; it resizes before it crops).

Stock loading (no Phoenix installed; paths only, nothing downloaded):

    AutoModelForImageTextToText.from_pretrained(DIR, trust_remote_code=True)
    AutoProcessor.from_pretrained(DIR, trust_remote_code=True)
    transformers serve --trust-remote-code --host 127.0.0.1 --port 8000 DIR

`transformers serve` refuses the constrained-choice fields (422 for `structured_outputs` and
`guided_choice`): point our `openai` backends at it with `--choice-field none`.

LoRA adapter directories (the `paper` preset) get none of this: the base LLaVA-1.5 they adapt is a
stock model with its own processor, and it stays one. A checkpoint written before these files existed
gets them with `python -m phoenix.mllm.export_stock DIR` (its weights are not rewritten). This module
imports no other Phoenix module but the conv-stem classes: `phoenix.mllm.checkpoint` calls it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from phoenix.mllm.remote_code import (
    AUTO_MAP,
    IMAGE_PROCESSOR_AUTO_MAP,
    IMAGE_PROCESSOR_CLASS,
    SHIPPED_FILES,
    shipped_paths,
)

STOCK_ARCHITECTURE = "LlavaForConditionalGeneration"
PROCESSOR_FILE = "processor_config.json"
CHAT_TEMPLATE_FILE = "chat_template.jinja"
IMAGE_PROCESSOR_FILE = "preprocessor_config.json"

# Our prompt out of an OpenAI-style conversation, as our own chat routes build it
# (phoenix.openai_routes.chat_inputs + phoenix.mllm.prompting.user_prompt): the question is the
# last user message's text parts, each kept when not blank, joined by newlines and stripped, any
# `<image>` in it removed; the image goes first when any user message carries one; earlier turns
# are not part of the prompt (our MLLMs answer one question about one frame). An assistant message
# after that question (a training sample) is rendered as its answer and EOS.
# One message's text parts into `ns.parts` (each kept when not blank), `ns.image` set when a user
# message carries an image: the part both templates below read a message with.
_MESSAGE_PARTS = (
    "{%- set ns.parts = [] -%}"
    "{%- if message['content'] is string -%}"
    "{%- set ns.parts = [message['content']] -%}"
    "{%- elif message['content'] is not none -%}"
    "{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' and message['role'] == 'user' -%}{%- set ns.image = true -%}"
    "{%- elif part['type'] == 'text' and part['text'] | trim -%}{%- set ns.parts = ns.parts + [part['text']] -%}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
)
CHAT_TEMPLATE = (
    "{%- set ns = namespace(image=false, parts=[], question='', answer=none) -%}"
    "{%- for message in messages -%}"
    + _MESSAGE_PARTS +
    "{%- if message['role'] == 'user' -%}"
    "{%- set ns.question = (ns.parts | join('\\n') | trim).replace('<image>', '') | trim -%}"
    "{%- set ns.answer = none -%}"
    "{%- elif message['role'] == 'assistant' -%}"
    "{%- set ns.answer = ns.parts | join('\\n') | trim -%}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{{- bos_token -}}USER: {% if ns.image %}<image>\n{% endif %}{{ ns.question }}"
    "{%- if ns.answer is not none %} ASSISTANT: {{ ns.answer }}{{ eos_token }}"
    "{%- elif add_generation_prompt %} ASSISTANT:{%- endif -%}"
)


# The same for a checkpoint that answers a question after earlier turns (an MCM trained with
# `--turn2-context`: phoenix.mllm.prompting.continued_turn): every user and assistant turn is
# rendered (system messages are not), the image first in the user message that carries it, an
# assistant turn as ` ASSISTANT: {answer}`, EOS only after an answer that ends the conversation.
CONVERSATION_TEMPLATE = (
    "{{- bos_token -}}"
    "{%- set ns = namespace(image=false, parts=[], started=false) -%}"
    "{%- for message in messages -%}"
    "{%- set ns.image = false -%}"
    + _MESSAGE_PARTS +
    "{%- set text = (ns.parts | join('\\n') | trim).replace('<image>', '') | trim -%}"
    "{%- if message['role'] == 'user' -%}"
    "{{- ' ' if ns.started else '' }}USER: {% if ns.image %}<image>\n{% endif %}{{ text }}"
    "{%- set ns.started = true -%}"
    "{%- elif message['role'] == 'assistant' -%}"
    "{{ ' ASSISTANT: ' ~ text }}{{ eos_token if loop.last else '' }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt and messages[-1]['role'] == 'user' %} ASSISTANT:{%- endif -%}"
)


def needs_remote_code(config) -> bool:
    """Whether the LLaVA config's vision tower is one stock transformers lacks (the conv stem)."""
    from phoenix.mllm.conv_stem_clip import VISION_MODEL_TYPE

    return getattr(config.vision_config, "model_type", None) == VISION_MODEL_TYPE


def stock_processor(config, tokenizer, transform, conversation: bool = False):
    """The LlavaProcessor that turns a chat into our prompt ids and our pixel values (its image
    processor the shipped one when the checkpoint ships code anyway, else LLaVA's own);
    `conversation`: its template renders the earlier turns too (CONVERSATION_TEMPLATE)."""
    from transformers import LlavaProcessor
    from transformers.models.llava.image_processing_pil_llava import LlavaImageProcessorPil

    image_processor_class = LlavaImageProcessorPil
    if needs_remote_code(config):
        from phoenix.mllm.remote_code.image_processing_phoenix_llava import PhoenixLlavaImageProcessor

        image_processor_class = PhoenixLlavaImageProcessor
    vision = config.vision_config
    image_processor = image_processor_class(
        size={"shortest_edge": transform.size},
        crop_size={"height": transform.size, "width": transform.size},
        image_mean=list(transform.mean),
        image_std=list(transform.std),
    )
    return LlavaProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        patch_size=int(vision.patch_size),
        vision_feature_select_strategy=config.vision_feature_select_strategy,
        # CLIP's CLS token: the tower yields (S/p)^2 + 1 features; "default" drops the CLS again.
        num_additional_image_tokens=1,
        chat_template=CONVERSATION_TEMPLATE if conversation else CHAT_TEMPLATE,
        image_token=tokenizer.convert_ids_to_tokens(int(config.image_token_index)),
    )


def write_stock_files(directory: Path | str, config, tokenizer, transform, conversation: bool = False) -> list[str]:
    """After `save_pretrained` of a full model into `directory`: its processor, and for a conv-stem
    tower the shipped code and config.json's `auto_map`. Returns the names written or changed."""
    directory = Path(directory)
    processor = stock_processor(config, tokenizer, transform, conversation)
    processor.save_pretrained(directory)
    written = [PROCESSOR_FILE, CHAT_TEMPLATE_FILE]
    if needs_remote_code(config):
        for source in shipped_paths():
            shutil.copyfile(source, directory / source.name)
        written += list(SHIPPED_FILES)
        _point_config_at_remote_code(directory / "config.json")
        # preprocessor_config.json (AutoImageProcessor on its own reads it) names the same class.
        processor.image_processor.save_pretrained(directory)
        _update_json(directory / IMAGE_PROCESSOR_FILE, lambda raw: raw.update(auto_map=dict(IMAGE_PROCESSOR_AUTO_MAP)))
        _update_json(directory / PROCESSOR_FILE, _image_processor_auto_map)
        written += ["config.json", IMAGE_PROCESSOR_FILE]
    return written


def _update_json(path: Path, change) -> None:
    raw = json.loads(path.read_text())
    change(raw)
    path.write_text(json.dumps(raw, indent=2, sort_keys=True) + "\n")


def _image_processor_auto_map(raw: dict) -> None:
    nested = raw.get("image_processor")
    if not isinstance(nested, dict):  # a transformers that keeps it in preprocessor_config.json only
        return
    nested["image_processor_type"] = IMAGE_PROCESSOR_CLASS
    nested["auto_map"] = dict(IMAGE_PROCESSOR_AUTO_MAP)


def _point_config_at_remote_code(path: Path) -> None:
    """config.json as stock transformers must read it: our model type (so loading it asks for
    trust_remote_code instead of failing on the tower), the auto_map, the stock architecture."""
    from phoenix.mllm.conv_stem_clip import LLAVA_MODEL_TYPE

    def change(raw: dict) -> None:
        raw["model_type"] = LLAVA_MODEL_TYPE
        raw["auto_map"] = dict(AUTO_MAP)
        raw["architectures"] = [STOCK_ARCHITECTURE]

    _update_json(path, change)
