"""Stock Hugging Face tooling loads and serves our MLLM checkpoints (issue 12, section 5).

A tiny `cpu`-style MPM (conv-stem tower, support.mpm) is loaded by plain transformers in a fresh
`python -I` process that cannot import `phoenix` (`AutoModelForImageTextToText` /
`AutoProcessor` with `trust_remote_code=True`), and served by `transformers serve` to our own
`openai` MPM backend; both must give our greedy answers, prompt ids and pixel values exactly.
A checkpoint saved before the stock files existed still loads here and gets them by export.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from PIL import Image

from conftest import RunningServer
from phoenix.launcher import free_port
from phoenix.mllm.checkpoint import image_token_count, load_mllm
from phoenix.mllm.export_stock import main
from phoenix.mllm.decoding import generate
from phoenix.mllm.hf_export import CHAT_TEMPLATE, stock_processor
from phoenix.mllm.motion import mpm_human_turn, mpm_question, predict_motion
from phoenix.mllm.prompting import continued_turn, user_prompt
from phoenix.mllm.remote_code import AUTO_MAP, SHIPPED_FILES, shipped_paths
from phoenix.vocabulary import vocabulary_hash
from support.mpm import CLASS_ANSWERS, TASK, class_image, shared_tiny_checkpoint

QUESTION = mpm_question(TASK)
TURN = mpm_human_turn(TASK)
RNG = np.random.default_rng(12)
# The model's own size (no resize), a square camera frame it shrinks, and non-square frames
# (centre crop first, as ImageTransform does).
FRAMES = (
    [class_image(k, rng=RNG) for k in range(4)]
    + [np.asarray(Image.fromarray(class_image(k, rng=RNG)).resize((84, 84), Image.BICUBIC)) for k in (0, 2)]
    + [class_image(1, size=48, rng=RNG)[4:44], class_image(3, size=48, rng=RNG)[:, 2:38]]
)

# Run by `python -I` (no PYTHONPATH, no script directory on sys.path) with every `phoenix`
# import refused: what a user with plain transformers and our checkpoint directory has.
STOCK_SCRIPT = r"""
import importlib.abc, json, sys

class NoPhoenix(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "phoenix" or name.startswith("phoenix."):
            raise ImportError("phoenix must not be imported here: " + name)

sys.meta_path.insert(0, NoPhoenix())
spec = json.load(open(sys.argv[1]))
import numpy as np, torch
from transformers import AutoModelForImageTextToText, AutoProcessor

results = {}
for job in spec["jobs"]:
    directory, trust = job["dir"], job["trust_remote_code"]
    result = {}
    if trust:  # the checkpoint ships code: loading it must ask for trust, not half-load
        try:
            AutoModelForImageTextToText.from_pretrained(directory, trust_remote_code=False)
            result["untrusted"] = "loaded"
        except ValueError as exc:
            result["untrusted"] = str(exc)
    model = AutoModelForImageTextToText.from_pretrained(directory, trust_remote_code=trust).eval()
    processor = AutoProcessor.from_pretrained(directory, trust_remote_code=trust)
    result["classes"] = [type(model).__name__, type(model.model.vision_tower).__name__,
                         type(processor).__name__, type(processor.image_processor).__name__]
    result["texts"], result["input_ids"], pixels = [], [], []
    for frame in job["frames"]:
        messages = [{"role": "user", "content": [{"type": "image", "path": frame}, {"type": "text", "text": spec["question"]}]}]
        inputs = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=True,
                                               return_dict=True, return_tensors="pt")
        result["input_ids"].append(inputs["input_ids"][0].tolist())
        pixels.append(inputs["pixel_values"][0].numpy())
        if job["generate"]:
            with torch.inference_mode():
                out = model.generate(**inputs, max_new_tokens=32, do_sample=False)
            result["texts"].append(processor.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True).strip())
    np.save(job["pixels"], np.stack(pixels))
    result["phoenix_imported"] = sorted(m for m in sys.modules if m == "phoenix" or m.startswith("phoenix."))
    results[directory] = result
json.dump(results, open(spec["out"], "w"))
"""


def stock_env(tmp: Path) -> dict:
    """Offline, the dynamic-module cache in the test's own directory, nothing from PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(HF_HUB_OFFLINE="1", HF_MODULES_CACHE=str(tmp / "hf_modules"), TOKENIZERS_PARALLELISM="false")
    return env


def write_frames(directory: Path, frames) -> list[str]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, frame in enumerate(frames):
        path = directory / f"frame{i}.png"
        Image.fromarray(frame).save(path)
        paths.append(str(path))
    return paths


def read_png(path: str) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture(scope="module")
def checkpoint() -> Path:
    return shared_tiny_checkpoint()


@pytest.fixture(scope="module")
def mllm(checkpoint):
    return load_mllm(checkpoint, vocabulary_hash())


@pytest.fixture(scope="module")
def frame_paths(tmp_path_factory) -> list[str]:
    return write_frames(tmp_path_factory.mktemp("frames"), FRAMES)


def test_checkpoint_carries_the_stock_files(checkpoint, mllm):
    files = {p.name for p in checkpoint.iterdir()}
    assert {"config.json", "model.safetensors", "generation_config.json", "tokenizer.json", "tokenizer_config.json",
            "preprocessor_config.json", "processor_config.json", "chat_template.jinja", *SHIPPED_FILES} <= files, files
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["model_type"] == "phoenix_llava" and config["auto_map"] == AUTO_MAP
    assert config["architectures"] == ["LlavaForConditionalGeneration"]  # what `transformers serve` instantiates
    assert config["vision_config"]["model_type"] == "phoenix_conv_clip_vision"  # the tiny preset has the conv stem
    processor = json.loads((checkpoint / "processor_config.json").read_text())
    assert processor["processor_class"] == "LlavaProcessor" and processor["patch_size"] == 8
    assert processor["num_additional_image_tokens"] == 1 and processor["vision_feature_select_strategy"] == "default"
    assert processor["image_processor"]["auto_map"]["AutoImageProcessor"].endswith(".PhoenixLlavaImageProcessor")
    assert (checkpoint / "chat_template.jinja").read_text() == CHAT_TEMPLATE
    for source in shipped_paths():  # the code that trained it, and none of it imports phoenix
        shipped = (checkpoint / source.name).read_text()
        assert shipped == source.read_text()
        modules = {a.name for n in ast.walk(ast.parse(shipped)) if isinstance(n, ast.Import) for a in n.names}
        modules |= {n.module or "" for n in ast.walk(ast.parse(shipped)) if isinstance(n, ast.ImportFrom)}
        assert not any(m.split(".")[0] == "phoenix" for m in modules), (source.name, modules)
    # Our own loader builds our classes from it, executing none of the shipped files.
    assert type(mllm.model).__module__ == "phoenix.mllm.remote_code.modeling_phoenix_llava"


def test_chat_template_renders_our_prompt_for_any_conversation(mllm):
    processor = stock_processor(mllm.llava_config, mllm.tokenizer, mllm.transform)
    image = {"type": "image"}

    def prompt(messages, **kwargs):
        return processor.apply_chat_template(messages, add_generation_prompt=True, **kwargs)

    ours = mllm.codec.prompt_text(TURN)
    assert prompt([{"role": "user", "content": [image, {"type": "text", "text": QUESTION}]}]) == "<s>" + ours
    # Text before the image, blank parts, <image> typed into the text: our routes' question all the same.
    assert prompt([{"role": "user", "content": [{"type": "text", "text": " " + QUESTION}, {"type": "text", "text": "  "},
                                                image, {"type": "text", "text": "<image>"}]}]) == "<s>" + ours
    # The MCM's second turn with its history: the image of the first turn, only the last question.
    second = mpm_question("grasp the red cube")
    history = [{"role": "system", "content": "be brief"},
               {"role": "user", "content": [image, {"type": "text", "text": "To lift the red cube, ... Is there anything wrong?"}]},
               {"role": "assistant", "content": "Yes. It is not above. I need to grasp the red cube."},
               {"role": "user", "content": second}]
    assert prompt(history) == "<s>" + mllm.codec.prompt_text(user_prompt(second))
    # A training sample: the answer then EOS, as our trainer lays it out.
    sample = [{"role": "user", "content": [image, {"type": "text", "text": QUESTION}]},
              {"role": "assistant", "content": CLASS_ANSWERS[0]}]
    assert processor.apply_chat_template(sample) == f"<s>{ours} {CLASS_ANSWERS[0]}</s>"
    # Tokenized with the image, the stock processor gives our ids: one placeholder per vision feature.
    inputs = processor.apply_chat_template(
        [{"role": "user", "content": [{"type": "image", "image": Image.fromarray(FRAMES[0])}, {"type": "text", "text": QUESTION}]}],
        add_generation_prompt=True, tokenize=True, return_dict=True)
    assert inputs["input_ids"][0] == mllm.codec.prompt_ids(TURN)
    assert inputs["input_ids"][0].count(mllm.llava_config.image_token_index) == image_token_count(mllm.llava_config) == 16



def test_the_conversation_template_renders_the_turns_a_context_mcm_was_trained_on(mllm):
    """An MCM trained with --turn2-context answers turn 2 after the first exchange: its template
    renders that exchange as `continued_turn` lays it out, and one question as the plain template does."""
    conversation = stock_processor(mllm.llava_config, mllm.tokenizer, mllm.transform, conversation=True)
    plain = stock_processor(mllm.llava_config, mllm.tokenizer, mllm.transform)
    image = {"type": "image"}
    first_q, first_a = "To lift the red cube, I need to move arm upward. Is there anything wrong?", "Yes. It is not above. I need to grasp the red cube."
    second = mpm_question("grasp the red cube")
    history = [{"role": "user", "content": [image, {"type": "text", "text": first_q}]},
               {"role": "assistant", "content": first_a},
               {"role": "user", "content": second}]
    ours = mllm.codec.prompt_text(continued_turn(user_prompt(first_q), first_a, second))
    assert ours == f"USER: <image>\n{first_q} ASSISTANT: {first_a} USER: {second} ASSISTANT:"
    assert conversation.apply_chat_template(history, add_generation_prompt=True) == "<s>" + ours
    one = [{"role": "user", "content": [image, {"type": "text", "text": QUESTION}]}]
    assert conversation.apply_chat_template(one, add_generation_prompt=True) == plain.apply_chat_template(
        one, add_generation_prompt=True) == "<s>" + mllm.codec.prompt_text(TURN)
    # a training sample: EOS after the answer that ends it, none after the first
    sample = history + [{"role": "assistant", "content": CLASS_ANSWERS[0]}]
    assert conversation.apply_chat_template(sample) == f"<s>{ours} {CLASS_ANSWERS[0]}</s>"

def test_plain_transformers_loads_and_generates_as_phoenix_does(checkpoint, mllm, frame_paths, tmp_path):
    """A fresh interpreter without phoenix: same prompt ids, pixel values and greedy text."""
    from phoenix.mllm.checkpoint import MLLM, MLLMMeta
    from phoenix.mllm.presets import SmallModelSize
    from phoenix.mllm.small_llava import build_small_llava
    from support.mpm import TINY_SIZE

    # A plain-CLIP tower (no stem) stays a stock LLaVA: no code shipped, none trusted.
    plain_dir = tmp_path / "plain"
    size = SmallModelSize(**{**TINY_SIZE, "conv_stem": ()})
    MLLM(build_small_llava(size, mllm.tokenizer, seed=3), mllm.tokenizer, mllm.transform, None).save(
        plain_dir, MLLMMeta(purpose="mpm", preset="test", vocabulary_hash=vocabulary_hash()))
    assert not any(p.suffix == ".py" for p in plain_dir.iterdir())
    assert json.loads((plain_dir / "config.json").read_text())["model_type"] == "llava"
    plain = load_mllm(plain_dir)

    square = [p for p, f in zip(frame_paths, FRAMES) if f.shape[0] == f.shape[1]]
    jobs = [
        {"dir": str(checkpoint), "trust_remote_code": True, "frames": frame_paths, "generate": True,
         "pixels": str(tmp_path / "pixels.npy")},
        {"dir": str(plain_dir), "trust_remote_code": False, "frames": square, "generate": False,
         "pixels": str(tmp_path / "plain_pixels.npy")},
    ]
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"jobs": jobs, "question": QUESTION, "out": str(tmp_path / "out.json")}))
    run = subprocess.run([sys.executable, "-I", "-c", STOCK_SCRIPT, str(spec)], cwd=tmp_path, env=stock_env(tmp_path),
                         stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-4000:]
    results = json.loads((tmp_path / "out.json").read_text())

    stock = results[str(checkpoint)]
    assert stock["phoenix_imported"] == []
    assert "trust_remote_code" in stock["untrusted"]
    assert stock["classes"] == ["PhoenixLlavaForConditionalGeneration", "ConvStemCLIPVisionModel",
                                "LlavaProcessor", "PhoenixLlavaImageProcessor"]
    images = [read_png(p) for p in frame_paths]
    ours = [generate(mllm, image, TURN).text for image in images]
    assert stock["texts"] == ours
    assert ours[:4] == list(CLASS_ANSWERS)  # it learned the task: the comparison means something
    assert all(ids == mllm.codec.prompt_ids(TURN) for ids in stock["input_ids"])
    assert torch.equal(torch.from_numpy(np.load(jobs[0]["pixels"])), mllm.pixel_values(images))

    untrusted = results[str(plain_dir)]
    assert untrusted["classes"] == ["LlavaForConditionalGeneration", "CLIPVisionModel", "LlavaProcessor", "LlavaImageProcessorPil"]
    assert all(ids == plain.codec.prompt_ids(TURN) for ids in untrusted["input_ids"])
    assert torch.equal(torch.from_numpy(np.load(jobs[1]["pixels"])), plain.pixel_values([read_png(p) for p in square]))


class TransformersServe:
    """`transformers serve` on a loopback port, pinned to one checkpoint."""

    def __init__(self, model: Path, tmp: Path, timeout_s: float = 150.0) -> None:
        executable = shutil.which("transformers", path=str(Path(sys.executable).parent))
        assert executable, "the transformers CLI is not installed next to this interpreter"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = tmp / "transformers-serve.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [executable, "serve", "--trust-remote-code", "--host", "127.0.0.1", "--port", str(self.port),
             "--device", "cpu", "--log-level", "warning", str(model)],
            cwd=tmp, env=stock_env(tmp), stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True,  # its model process too is in the group stop() ends
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"transformers serve exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/health", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        self.stop()
        raise RuntimeError(f"transformers serve was not healthy after {timeout_s:.0f} s:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()[-4000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        try:  # whatever of its process group outlived it (the model's process)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self._log.close()


@pytest.fixture(scope="module")
def hf_server(checkpoint, tmp_path_factory):
    server = TransformersServe(checkpoint, tmp_path_factory.mktemp("serve"))
    yield server
    server.stop()


@pytest.fixture(scope="module")
def mpm_gateway(hf_server, checkpoint):
    """Our MPM server with the `openai` backend, upstream `transformers serve` (which takes no
    constrained-choice field: --choice-field none)."""
    server = RunningServer(["serve", "mpm", "--backend", "openai", "--base-url", f"{hf_server.url}/v1",
                            "--model", str(checkpoint), "--choice-field", "none", "--timeout", "60"])
    yield server
    server.stop()


def test_transformers_serve_answers_as_the_local_backend(mpm_gateway, hf_server, checkpoint, mllm, frame_paths):
    import openai

    from phoenix.imaging import encode_png

    images = [read_png(p) for p in frame_paths]
    for image in images:
        r = httpx.post(f"{mpm_gateway.url}/v1/motion", json={"image": encode_png(image), "task": TASK}, timeout=120)
        assert r.status_code == 200, (r.text, hf_server.log())
        body = r.json()
        local = predict_motion(mllm, image, TASK, "greedy")
        assert body["backend"] == "openai" and body["decoding"] == "remote-free"
        assert body["raw_text"] == local.raw_text and body["instruction"]["index"] == local.index
    # The OpenAI SDK straight at transformers serve: the MCM's second turn, history and all.
    client = openai.OpenAI(base_url=f"{hf_server.url}/v1", api_key="none", max_retries=0, timeout=120)
    uri = f"data:image/png;base64,{encode_png(images[2])}"
    goal = mpm_question("grasp the red cube")
    assert [m.id for m in client.models.list().data] == [str(checkpoint)]
    reply = client.chat.completions.create(model=str(checkpoint), temperature=0.0, max_tokens=32, messages=[
        {"role": "user", "content": [{"type": "image_url", "image_url": {"url": uri}},
                                     {"type": "text", "text": "To lift the red cube, I need to move arm upward. Is there anything wrong?"}]},
        {"role": "assistant", "content": "Yes. I need to grasp the red cube."},
        {"role": "user", "content": goal},
    ])
    assert reply.choices[0].message.content.strip() == generate(mllm, images[2], user_prompt(goal)).text


def test_an_old_checkpoint_still_loads_and_gets_the_stock_files(checkpoint, mllm, tmp_path, capsys):
    """The layout before this change: a `llava` config.json naming the tower's model type, no
    processor, no shipped code. Our loader reads it; export adds what stock tooling needs."""
    old = tmp_path / "old"
    shutil.copytree(checkpoint, old)
    for name in (*SHIPPED_FILES, "processor_config.json", "chat_template.jinja"):
        (old / name).unlink()
    config = json.loads((old / "config.json").read_text())
    config["model_type"] = "llava"
    del config["auto_map"]
    (old / "config.json").write_text(json.dumps(config))
    mllm.transform.save(old)  # the stock LLaVA image processor config it had
    loaded = load_mllm(old, vocabulary_hash())
    ids = torch.tensor([mllm.codec.prompt_ids(TURN)])
    pixels = mllm.pixel_values([FRAMES[1]])
    with torch.no_grad():
        assert torch.equal(loaded.model(input_ids=ids, pixel_values=pixels).logits,
                           mllm.model(input_ids=ids, pixel_values=pixels).logits)
    assert main([str(old.parent / "missing")]) == 1 and "no such checkpoint" in capsys.readouterr().err
    assert main([str(old)]) == 0  # python -m phoenix.mllm.export_stock DIR
    out = capsys.readouterr().out
    assert all(name in out for name in (*SHIPPED_FILES, "config.json", "chat_template.jinja")), out
    for name in ("config.json", "processor_config.json", "preprocessor_config.json", *SHIPPED_FILES):
        assert (old / name).read_text() == (checkpoint / name).read_text(), name
    again = load_mllm(old, vocabulary_hash())
    assert type(again.model).__name__ == "PhoenixLlavaForConditionalGeneration"


@pytest.mark.slow
def test_an_mcm_checkpoint_served_by_transformers_answers_both_turns_as_ours(tmp_path):
    """The MCM is saved the same way: `transformers serve` behind our `openai` MCM backend gives
    our greedy two-turn answers (the second turn's history is dropped by the chat template, as
    our own chat routes drop it)."""
    from phoenix.imaging import encode_png
    from phoenix.mllm.correction import correct
    from phoenix.vocabulary import VOCABULARY, index_of
    from support.mcm import TASK_TEXT, WRONG, train_tiny_mcm, write_mcm_export

    model_dir = train_tiny_mcm(tmp_path / "run", write_mcm_export(tmp_path))
    assert {*SHIPPED_FILES, "processor_config.json", "chat_template.jinja"} <= {p.name for p in model_dir.iterdir()}
    mcm = load_mllm(model_dir, vocabulary_hash())
    serve = TransformersServe(model_dir, tmp_path)
    gateway = None
    try:
        gateway = RunningServer(["serve", "mcm", "--backend", "openai", "--base-url", f"{serve.url}/v1",
                                 "--model", str(model_dir), "--choice-field", "none", "--timeout", "60"])
        rng, failures = np.random.default_rng(5), 0
        for k in range(4):
            image = class_image(k, rng=rng)
            for proposal in (index_of(CLASS_ANSWERS[k]), index_of(WRONG[k][0])):
                r = httpx.post(f"{gateway.url}/v1/correct", timeout=120,
                               json={"image": encode_png(image), "task": TASK_TEXT, "proposal_index": proposal})
                assert r.status_code == 200, (r.text, serve.log())
                remote, local = r.json(), correct(mcm, image, TASK_TEXT, proposal, "greedy")
                assert remote["turn1_text"] == local.turn1_text and remote["failure"] == local.failure
                assert remote["goal"] == local.goal and remote["instruction"]["text"] == VOCABULARY[local.instruction]
                if local.failure:  # the relay asks turn 2 for up to 48 tokens, `correct` for 32
                    turn2 = generate(mcm, image, user_prompt(mpm_question(local.goal)), max_new_tokens=48).text
                    assert remote["turn2_text"] == turn2
                    failures += 1
        assert failures >= 2  # both turns were compared
    finally:
        if gateway is not None:
            gateway.stop()
        serve.stop()
