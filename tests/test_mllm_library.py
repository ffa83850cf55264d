"""The shared MLLM library: tokenizer, small LLaVA from configs, save/load round trip,
vocabulary refusal, batched candidate scoring, greedy decoding, training, resume, LoRA."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from phoenix.mllm.checkpoint import META_FILE, MLLM, CheckpointError, MLLMMeta, load_mllm
from phoenix.mllm.decoding import ScoreRequest, generate, score_candidates, score_candidates_many
from phoenix.mllm.images import ImageTransform
from phoenix.mllm.presets import SmallModelSize
from phoenix.mllm.small_llava import build_small_llava
from phoenix.mllm.tokenizer import train_tokenizer
from phoenix.vocabulary import VOCABULARY, vocabulary_hash
from phoenix.mllm.motion import mpm_human_turn
from support.mpm import CLASS_ANSWERS, TASK, TINY_SIZE, class_image, class_samples, shared_tiny_checkpoint, tiny_preset

TURN = mpm_human_turn(TASK)
# .py: the model code shipped for stock `trust_remote_code` loading; our own loader never runs it.
ALLOWED_SUFFIXES = {".json", ".safetensors", ".png", ".md", ".txt", ".jinja", ".py"}


@pytest.fixture(scope="module")
def tokenizer():
    return train_tokenizer(list(VOCABULARY) + [f"USER: {TURN} ASSISTANT:"], vocab_size=400)


@pytest.fixture(scope="module")
def random_mllm(tokenizer, tmp_path_factory) -> tuple[MLLM, Path]:
    """An untrained tiny LLaVA, saved and loaded back."""
    size = SmallModelSize(**TINY_SIZE)
    model = build_small_llava(size, tokenizer, seed=1)
    directory = tmp_path_factory.mktemp("random_llava")
    MLLM(model, tokenizer, ImageTransform(size.image_size), None).save(
        directory, MLLMMeta(purpose="mpm", preset="test", vocabulary_hash=vocabulary_hash())
    )
    return load_mllm(directory, vocabulary_hash()), directory


@pytest.fixture(scope="module")
def trained_dir() -> Path:
    return shared_tiny_checkpoint()


def test_tokenizer_round_trips_vocabulary_and_unseen_text(tokenizer):
    for text in VOCABULARY + ("open the drawer, then wipe the table — ünïcode",):
        ids = tokenizer(text, add_special_tokens=False)["input_ids"]
        assert tokenizer.decode(ids) == text
    # Vocabulary words were in the corpus: whole words, not bytes.
    assert len(tokenizer(VOCABULARY[1], add_special_tokens=False)["input_ids"]) <= len(VOCABULARY[1].split()) + 1


def test_save_pretrained_round_trip_loads_like_a_real_checkpoint(random_mllm, tokenizer):
    from transformers import AutoTokenizer, LlavaForConditionalGeneration

    mllm, directory = random_mllm
    files = {p.name for p in directory.iterdir()}
    assert {"config.json", "model.safetensors", "tokenizer.json", "preprocessor_config.json", META_FILE} <= files
    assert all(Path(f).suffix in ALLOWED_SUFFIXES for f in files), files  # no pickles
    plain = LlavaForConditionalGeneration.from_pretrained(directory, local_files_only=True).eval()
    plain_tok = AutoTokenizer.from_pretrained(directory, local_files_only=True)
    assert plain_tok(VOCABULARY[3])["input_ids"] == tokenizer(VOCABULARY[3])["input_ids"]
    ids = torch.tensor([mllm.codec.prompt_ids(TURN)])
    pixels = mllm.pixel_values([class_image(0)])
    with torch.no_grad():
        assert torch.equal(plain(input_ids=ids, pixel_values=pixels).logits, mllm.model(input_ids=ids, pixel_values=pixels).logits)


def test_prompt_expands_one_image_token_per_vision_feature(random_mllm):
    mllm, _ = random_mllm
    ids = mllm.codec.prompt_ids(TURN)
    expected = (TINY_SIZE["image_size"] // TINY_SIZE["patch_size"]) ** 2
    assert ids.count(mllm.llava_config.image_token_index) == expected
    assert ids[0] == mllm.tokenizer.bos_token_id
    with pytest.raises(ValueError, match="exactly one"):
        mllm.codec.prompt_ids("no image here")


def test_other_vocabulary_is_refused_with_both_hashes(random_mllm, tmp_path):
    _, directory = random_mllm
    copy = tmp_path / "copy"
    copy.mkdir()
    for p in directory.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    meta = json.loads((copy / META_FILE).read_text())
    meta["vocabulary_hash"] = "0123456789abcdef"
    (copy / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=f"0123456789abcdef.*{vocabulary_hash()}"):
        load_mllm(copy, vocabulary_hash())
    (copy / META_FILE).unlink()
    with pytest.raises(CheckpointError, match="not a Phoenix checkpoint"):
        load_mllm(copy, vocabulary_hash())


@pytest.mark.parametrize("make", ["missing", "file", "empty"])
def test_unusable_checkpoint_paths_say_why(tmp_path, make):
    path = tmp_path / "ckpt"
    if make == "file":
        path.write_text("x")
    elif make == "empty":
        path.mkdir()
    with pytest.raises(CheckpointError, match=str(path)):
        load_mllm(path, vocabulary_hash())


def test_answers_are_tokenised_once_alone_where_they_cannot_merge_into_the_prompt(random_mllm):
    from phoenix.mllm.correction import mcm_question
    from phoenix.mllm.prompting import _alone, user_prompt

    mllm, _ = random_mllm
    codec = mllm.codec
    answers = ("No.", "Yes. The gripper is not above the red cube. I need to grasp the red cube.", *VOCABULARY)
    questions = [TURN, user_prompt(mcm_question("stack the red cube", VOCABULARY[3])),
                 user_prompt(mcm_question("lift it", VOCABULARY[0], [VOCABULARY[5], VOCABULARY[0], VOCABULARY[36]])),
                 user_prompt("ünïcode?!")]
    alone = _alone(codec, answers)
    assert alone is not None  # a byte-level BPE splits before the answer's space: tokenised once
    for question in questions:  # the same ids as tokenising every answer after each question
        assert codec.answers_ids(question, answers) == codec._answers_after(codec.prompt_text(question), answers)
        assert codec.answers_ids(question, answers) == [list(a) for a in alone]
    # a prompt that ends in a space, or an answer that starts with one, may merge: tokenised after the prompt
    spaced = replace(codec, prompt_format="USER: {prompt} ASSISTANT: ")
    assert not spaced._splits_at_end(spaced.prompt_text(TURN), answers)
    assert not codec._splits_at_end(codec.prompt_text(TURN), (" No.",))
    assert spaced.answers_ids(TURN, answers) == spaced._answers_after(spaced.prompt_text(TURN), answers)


def test_batched_scoring_equals_teacher_forcing_each_candidate(random_mllm):
    mllm, _ = random_mllm
    image = class_image(2, rng=np.random.default_rng(3))
    scores = score_candidates(mllm, image, TURN, VOCABULARY)
    assert scores.logprobs.shape == (37,)
    assert scores.probabilities.sum() == pytest.approx(1.0)
    prompt = mllm.codec.prompt_ids(TURN)
    pixels = mllm.pixel_values([image])
    for k in range(len(VOCABULARY)):  # every branch of the candidates' prefix tree
        answer = mllm.codec.answer_ids(TURN, VOCABULARY[k])
        with torch.no_grad():
            logits = mllm.model(input_ids=torch.tensor([prompt + answer]), pixel_values=pixels).logits[0]
        logp = torch.log_softmax(logits.float(), -1)
        expected = sum(float(logp[len(prompt) - 1 + j, t]) for j, t in enumerate(answer))
        assert scores.logprobs[k] == pytest.approx(expected, abs=1e-3)


def test_the_candidate_tree_feeds_each_shared_prefix_once(random_mllm):
    from phoenix.mllm.decoding import _candidate_tree

    mllm, _ = random_mllm
    tree = _candidate_tree(mllm.codec, TURN, tuple(VOCABULARY))
    answers = [mllm.codec.answer_ids(TURN, v) for v in VOCABULARY]
    prefixes = {tuple(a[:j]) for a in answers for j in range(1, len(a))}
    assert len(tree.tokens) == len(prefixes) < sum(len(a) - 1 for a in answers)
    for c, answer in enumerate(answers):  # candidate c's j-th scored node is its (j+1)-token prefix
        for j in range(len(answer) - 1):
            k = int(tree.node[c, j])
            assert int(tree.depth[k]) == j and int(tree.tokens[k]) == answer[j] and int(tree.token[c, j]) == answer[j + 1]
            # it sees exactly the nodes of its own shorter prefixes
            assert int(tree.ancestors[k].sum()) == j + 1
            assert all(tree.ancestors[k, int(tree.node[c, i])] for i in range(j + 1))
        assert int(tree.mask[c].sum()) == len(answer) - 1 and tree.counts[c] == len(answer)


def test_scoring_many_frames_at_once_equals_scoring_each_alone(random_mllm, monkeypatch):
    """Prompts of two lengths share one pass, the shorter left-padded."""
    mllm, _ = random_mllm
    rng = np.random.default_rng(4)
    other = mpm_human_turn("lift the red cube off the table and hold it up high")
    assert len(mllm.codec.prompt_ids(other)) != len(mllm.codec.prompt_ids(TURN))
    requests = [ScoreRequest(class_image(k % 3, rng=rng), turn, tuple(VOCABULARY))
                for k, turn in enumerate([TURN, TURN, other, TURN, other])]
    import phoenix.mllm.decoding as decoding

    passes = []
    real_group = decoding._score_group
    monkeypatch.setattr(decoding, "_score_group", lambda m, group: passes.append(len(group)) or real_group(m, group))
    together = score_candidates_many(mllm, requests)
    assert passes == [5]  # one prefill for all five, the shorter prompts padded
    monkeypatch.undo()
    for request, scores in zip(requests, together):
        alone = score_candidates(mllm, request.image, request.human_turn, VOCABULARY)
        np.testing.assert_allclose(scores.logprobs, alone.logprobs, atol=1e-4)
        np.testing.assert_allclose(scores.probabilities, alone.probabilities, atol=1e-5)
        assert scores.prompt_tokens == alone.prompt_tokens and list(scores.token_counts) == list(alone.token_counts)
    assert not np.allclose(together[0].logprobs, together[1].logprobs)  # different frames, different scores


def test_requests_with_other_candidates_share_the_pass_and_score_as_alone(random_mllm, monkeypatch):
    """An MCM batch mixes first-turn answers and second-turn instructions: one prefill and one
    tree pass for all (the smaller trees padded), each request scored as it would be alone."""
    mllm, _ = random_mllm
    rng = np.random.default_rng(5)
    answers = ("No.", "Yes. The gripper is open. I need to grasp the red cube.", "Yes. I need to lift the red cube.")
    one_token = ("No.",)  # a single candidate: the smallest tree
    other = mpm_human_turn("lift the red cube off the table and hold it up high")
    requests = [ScoreRequest(class_image(0, rng=rng), TURN, tuple(VOCABULARY)),
                ScoreRequest(class_image(1, rng=rng), other, answers),
                ScoreRequest(class_image(2, rng=rng), TURN, one_token),
                ScoreRequest(class_image(1, rng=rng), TURN, answers)]
    import phoenix.mllm.decoding as decoding

    passes = []
    real_group = decoding._score_group
    monkeypatch.setattr(decoding, "_score_group", lambda m, group: passes.append(len(group)) or real_group(m, group))
    together = score_candidates_many(mllm, requests)
    assert passes == [4]
    monkeypatch.undo()
    for request, scores in zip(requests, together):
        alone = score_candidates(mllm, request.image, request.human_turn, request.candidates)
        assert len(scores.logprobs) == len(request.candidates)
        np.testing.assert_allclose(scores.logprobs, alone.logprobs, atol=1e-4)
        assert list(scores.token_counts) == list(alone.token_counts)


def test_a_verdict_is_settled_by_the_bound_of_the_rests_shared_opening_or_scored_in_full(random_mllm):
    """`skip_below`: the tokens every candidate after the first opens with bound their total
    probability from above; under `skip_below` the rest are not scored, else they are, from the
    same prompt cache, exactly as without a bound, alone or batched beside ordinary requests."""
    mllm, _ = random_mllm
    rng = np.random.default_rng(6)
    answers = ("No.", "Yes. The gripper is open. I need to grasp the red cube.", "Yes. The gripper is low. I need to lift it.",
               "Yes. I need to lift the red cube.")
    image = class_image(1, rng=rng)
    plain = score_candidates(mllm, image, TURN, answers)
    share = float(np.exp(np.logaddexp.reduce(plain.logprobs[1:]) - np.logaddexp.reduce(plain.logprobs)))
    full = score_candidates(mllm, image, TURN, answers, skip_below=0.0)  # no bound is under 0: scored in full
    assert not full.skipped and full.rest_bound >= share - 1e-6
    np.testing.assert_allclose(full.logprobs, plain.logprobs, atol=1e-4)
    settled = score_candidates(mllm, image, TURN, answers, skip_below=full.rest_bound + 1e-3)
    assert settled.skipped and settled.rest_bound == pytest.approx(full.rest_bound, abs=1e-5)
    assert settled.logprobs[0] == pytest.approx(plain.logprobs[0], abs=1e-4) and np.isneginf(settled.logprobs[1:]).all()
    assert settled.best == 0 and settled.probabilities.tolist() == [1.0, 0.0, 0.0, 0.0]
    # batched with ordinary requests and with each other, each as alone
    requests = [ScoreRequest(image, TURN, answers, full.rest_bound + 1e-3), ScoreRequest(class_image(0, rng=rng), TURN, tuple(VOCABULARY)),
                ScoreRequest(image, TURN, answers, 0.0), ScoreRequest(class_image(2, rng=rng), TURN, answers),
                ScoreRequest(class_image(3, rng=rng), TURN, answers, 1.0)]
    for request, scores in zip(requests, score_candidates_many(mllm, requests)):
        alone = score_candidates(mllm, request.image, request.human_turn, request.candidates, request.skip_below)
        assert scores.skipped == alone.skipped and (scores.rest_bound is None) == (request.skip_below is None)
        np.testing.assert_allclose(scores.logprobs, alone.logprobs, atol=1e-4)
    # one candidate, or none shared: nothing to bound, scored in full
    assert not score_candidates(mllm, image, TURN, ("No.",), skip_below=1.0).skipped
    from phoenix.mllm.decoding import _bound_tree

    class Codec:  # the rest open with different tokens
        def answers_ids(self, human_turn, answers):
            return [[1, 2, 9], [3, 9], [4, 5, 9]]
    assert _bound_tree(Codec(), TURN, ("a", "b", "c")) is None


@pytest.mark.parametrize("workers", [1, 2])
def test_the_scoring_batcher_answers_concurrent_callers_and_stragglers_after_close(random_mllm, workers):
    from concurrent.futures import ThreadPoolExecutor

    from phoenix.batching import BatchSettings
    from phoenix.mllm.scoring_batcher import ModelLock, ScoringBatcher

    mllm, _ = random_mllm
    images = [class_image(k % 3, rng=np.random.default_rng(k)) for k in range(6)]
    scorer = ScoringBatcher(mllm, BatchSettings(max_batch=4, window_ms=30, workers=workers), ModelLock())
    with ThreadPoolExecutor(6) as pool:
        batched = list(pool.map(lambda im: scorer(mllm, im, TURN, VOCABULARY), images))
    for image, scores in zip(images, batched):
        np.testing.assert_allclose(scores.logprobs, score_candidates(mllm, image, TURN, VOCABULARY).logprobs, atol=1e-4)
    assert scorer.info()["batches"] < 6  # some requests shared a pass
    scorer.close()  # a reloaded server closes the old model's batcher; late calls are answered alone
    late = scorer(mllm, images[0], TURN, VOCABULARY)
    np.testing.assert_allclose(late.logprobs, batched[0].logprobs, atol=1e-4)


def test_the_model_lock_shares_between_batches_and_excludes_a_generation():
    import threading
    import time

    from phoenix.mllm.scoring_batcher import ModelLock

    lock, events, inside = ModelLock(), [], threading.Barrier(2, timeout=5)

    def batch(name):
        with lock.shared():
            inside.wait()  # both batches are inside at once, or this times out
            events.append(name)
            time.sleep(0.05)

    def generation():
        with lock.exclusive():
            events.append("generation")

    batches = [threading.Thread(target=batch, args=(f"batch {i}",)) for i in range(2)]
    for t in batches:
        t.start()
    time.sleep(0.02)
    writer = threading.Thread(target=generation)
    writer.start()
    for t in [*batches, writer]:
        t.join(timeout=5)
    assert events[-1] == "generation" and sorted(events[:2]) == ["batch 0", "batch 1"]


def test_greedy_decoding_equals_uncached_argmax(random_mllm):
    mllm, _ = random_mllm
    image = class_image(1)
    out = generate(mllm, image, TURN, max_new_tokens=6)
    ids = mllm.codec.prompt_ids(TURN)
    pixels = mllm.pixel_values([image])
    expected = []
    for _ in range(len(out.token_ids)):
        with torch.no_grad():
            logits = mllm.model(input_ids=torch.tensor([ids + expected]), pixel_values=pixels).logits[0, -1]
        expected.append(int(torch.argmax(logits)))
    assert out.token_ids == expected
    assert out.prompt_tokens == len(ids)


def test_trained_model_answers_each_class_both_ways(trained_dir):
    mllm = load_mllm(trained_dir, vocabulary_hash())
    rng = np.random.default_rng(99)  # fresh noise: not the training images
    for k, answer in enumerate(CLASS_ANSWERS):
        image = class_image(k, rng=rng)
        scores = score_candidates(mllm, image, TURN, VOCABULARY)
        assert VOCABULARY[scores.best] == answer
        assert scores.best_probability > 0.5
        out = generate(mllm, image, TURN)
        assert out.text == answer and out.finished


def test_training_run_layout_and_no_pickles(trained_dir):
    run = trained_dir.parent
    assert (run / "loss_curve.png").stat().st_size > 1000
    log = json.loads((run / "train_log.json").read_text())
    losses = [h["loss"] for h in log["history"]]
    assert losses[-1] < losses[0] / 10
    checkpoints = sorted((run / "checkpoints").iterdir())
    assert 1 <= len(checkpoints) <= 2
    for path in run.rglob("*"):
        if path.is_file():
            assert path.suffix in ALLOWED_SUFFIXES, path


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(directory / "model.safetensors"))


def test_resume_continues_exactly(tmp_path):
    from phoenix.mllm.training import RunConfig, TrainingError, train_mllm

    preset = tiny_preset(epochs=2, checkpoint_every=3, augment_shift=2)
    samples = class_samples(4)  # 16 samples: one step per epoch at batch 16 -> use batch 8
    preset = replace(preset, batch_size=8, micro_batch_size=4)  # 2 steps/epoch, 2 micro-batches/step
    common = dict(preset=preset, purpose="mpm", vocabulary_hash=vocabulary_hash(), progress=False,
                  tokenizer_corpus=list(VOCABULARY))
    straight = train_mllm(RunConfig(out=tmp_path / "a", **common), samples)
    train_mllm(RunConfig(out=tmp_path / "b", max_steps=3, **common), samples)
    with pytest.raises(TrainingError, match="--resume"):
        train_mllm(RunConfig(out=tmp_path / "b", **common), samples)
    resumed = train_mllm(RunConfig(out=tmp_path / "b", resume=True, **common), samples)
    assert resumed.steps == straight.steps == 4
    a, b = _weights(straight.model_dir), _weights(resumed.model_dir)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)
    with pytest.raises(TrainingError, match="no checkpoints"):
        train_mllm(RunConfig(out=tmp_path / "c", resume=True, **common), samples)


def test_init_from_starts_where_the_earlier_model_ended(trained_dir, tmp_path):
    from phoenix.mllm.training import RunConfig, train_mllm

    common = dict(preset=tiny_preset(epochs=1), purpose="mpm", vocabulary_hash=vocabulary_hash(), progress=False,
                  tokenizer_corpus=list(VOCABULARY), max_steps=1)
    fresh = train_mllm(RunConfig(out=tmp_path / "fresh", **common), class_samples(4))
    continued = train_mllm(RunConfig(out=tmp_path / "cont", init_from=trained_dir, **common), class_samples(4))
    assert continued.history[0]["loss"] < fresh.history[0]["loss"] / 10
    meta = json.loads((continued.model_dir / META_FILE).read_text())
    assert meta["extra"]["init_from"] == str(trained_dir)


def test_lora_adapter_on_a_saved_small_model(random_mllm, tmp_path):
    """The paper preset's path on a tiny base: LoRA + projector trained, adapter saved alone,
    re-loaded (merged and unmerged agree), vision tower untouched."""
    from phoenix.mllm.lora import trainable_parameter_count
    from phoenix.mllm.presets import PAPER, LoraSettings
    from phoenix.mllm.training import RunConfig, train_mllm

    _, base_dir = random_mllm
    preset = replace(PAPER, epochs=3, batch_size=8, micro_batch_size=4, dtype="float32", lr=5e-3, projector_lr=5e-4,
                     lora=LoraSettings(r=4, alpha=8, dropout=0.0), checkpoint_every=1000)
    result = train_mllm(
        RunConfig(preset=preset, out=tmp_path / "lora", base=base_dir, purpose="mpm", vocabulary_hash=vocabulary_hash(),
                  progress=False),
        class_samples(4),
    )
    files = {p.name for p in result.model_dir.iterdir()}
    assert {"adapter_model.safetensors", "adapter_config.json", META_FILE} <= files
    assert "model.safetensors" not in files  # only the adapter is saved
    assert result.history[-1]["loss"] < result.history[0]["loss"]

    from safetensors.torch import load_file

    saved = load_file(str(result.model_dir / "adapter_model.safetensors"))
    assert any("lora_A" in k for k in saved) and any("multi_modal_projector" in k for k in saved)
    assert not any("vision_tower" in k for k in saved)
    assert all("language_model" in k for k in saved if "lora_" in k)

    adapter = load_mllm(result.model_dir, vocabulary_hash(), merge_adapter=False, trainable=True)
    trainable, total = trainable_parameter_count(adapter.model)
    assert 0 < trainable < total
    merged = load_mllm(result.model_dir, vocabulary_hash())
    base = load_mllm(base_dir, vocabulary_hash())
    ids = torch.tensor([base.codec.prompt_ids(TURN)])
    pixels = base.pixel_values([class_image(3)])
    adapter.model.eval()
    with torch.no_grad():
        a = adapter.model(input_ids=ids, pixel_values=pixels).logits
        m = merged.model(input_ids=ids, pixel_values=pixels).logits
        b = base.model(input_ids=ids, pixel_values=pixels).logits
    torch.testing.assert_close(a, m, rtol=1e-4, atol=1e-4)
    assert (a - b).abs().max() > 1e-3
    base_vision = {k: v for k, v in base.model.state_dict().items() if "vision_tower" in k}
    merged_vision = {k: v for k, v in merged.model.state_dict().items() if "vision_tower" in k}
    for key, value in base_vision.items():
        assert torch.equal(value, merged_vision[key])


def test_paper_preset_without_base_is_refused(tmp_path):
    from phoenix.mllm.presets import PAPER
    from phoenix.mllm.training import RunConfig, TrainingError, train_mllm

    with pytest.raises(TrainingError, match="--base"):
        train_mllm(RunConfig(preset=PAPER, out=tmp_path / "p", purpose="mpm", vocabulary_hash=vocabulary_hash(),
                             progress=False), class_samples(1))


def test_optimizer_state_round_trip(tmp_path):
    from phoenix.mllm.state_io import load_optimizer, save_optimizer

    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    for _ in range(3):
        model(torch.randn(5, 4)).sum().backward()
        opt.step()
    save_optimizer(opt, tmp_path)
    clone = torch.optim.AdamW(model.parameters(), lr=1.0)
    load_optimizer(clone, tmp_path)
    a, b = opt.state_dict(), clone.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for pid in a["state"]:
        for name, value in a["state"][pid].items():
            torch.testing.assert_close(torch.as_tensor(value), torch.as_tensor(b["state"][pid][name]))


def test_conv_stem_tower_builds_saves_and_loads_like_clip(tokenizer, tmp_path):
    from transformers import LlavaForConditionalGeneration

    from phoenix.mllm.conv_stem_clip import ConvStem, ConvStemCLIPVisionModel
    from phoenix.mllm.presets import CPU, TrainPreset

    size = SmallModelSize(**{**TINY_SIZE, "conv_stem": (8,)})
    model = build_small_llava(size, tokenizer, seed=2)
    tower = model.model.vision_tower
    assert isinstance(tower, ConvStemCLIPVisionModel) and isinstance(tower.embeddings.patch_embedding, ConvStem)
    strides = [m.stride[0] for m in tower.embeddings.patch_embedding.modules() if isinstance(m, torch.nn.Conv2d)]
    assert np.prod(strides) == size.patch_size  # the same token grid as CLIP's patch convolution
    MLLM(model, tokenizer, ImageTransform(size.image_size), None).save(
        tmp_path, MLLMMeta(purpose="mpm", preset="test", vocabulary_hash=vocabulary_hash())
    )
    loaded = load_mllm(tmp_path, vocabulary_hash())
    plain = LlavaForConditionalGeneration.from_pretrained(tmp_path, local_files_only=True).eval()
    ids = torch.tensor([loaded.codec.prompt_ids(TURN)])
    pixels = loaded.pixel_values([class_image(1)])
    with torch.no_grad():
        reference = model.eval()(input_ids=ids, pixel_values=pixels).logits
        assert torch.equal(loaded.model(input_ids=ids, pixel_values=pixels).logits, reference)
        assert torch.equal(plain(input_ids=ids, pixel_values=pixels).logits, reference)
    # A preset naming a stem survives its JSON round trip (resume reads it back).
    preset = replace(CPU, small_model=size)
    assert TrainPreset.from_json(json.loads(json.dumps(preset.to_json()))) == preset


def test_tower_pretraining_teaches_the_tower_before_the_llava(tmp_path):
    from phoenix.mllm.tower_pretraining import pretrain_tower, vision_tower
    from phoenix.mllm.training import RunConfig, new_model, train_mllm

    samples = class_samples(8)
    preset = tiny_preset(tower_pretrain_epochs=12)
    cfg = RunConfig(preset=preset, out=tmp_path / "run", purpose="mpm", vocabulary_hash=vocabulary_hash(),
                    progress=False, max_steps=2, tokenizer_corpus=list(VOCABULARY))
    torch.manual_seed(0)
    mllm = new_model(cfg, samples)
    before = {k: v.clone() for k, v in vision_tower(mllm.model).state_dict().items()}
    summary = pretrain_tower(mllm, samples, epochs=12, progress=False, heldout=class_samples(2, seed=1))
    assert summary["classes"] == 4 and summary["train_accuracy"] >= 0.9  # four quadrant classes, learnt
    assert len(summary["heldout_accuracy"]) == 12 and summary["heldout_accuracy"][-1] >= 0.75
    after = vision_tower(mllm.model).state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    # In a run the preset's epochs pretrain first and the run records it.
    result = train_mllm(cfg, samples)
    state = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert state["tower_pretraining"]["epochs"] == 12 and result.steps == 2


def test_tower_pretraining_resumes_after_its_last_finished_epoch(tmp_path):
    """The `cpu` recipe's tower pretraining runs for half an hour or more: a run stopped in it
    resumes after its last finished epoch, to the weights an uninterrupted run ends with."""
    from phoenix.mllm.tower_pretraining import STATE_DIR, TowerStateError, pretrain_tower, vision_tower
    from phoenix.mllm.training import RunConfig, TrainingError, new_model, train_mllm

    samples = class_samples(4)
    run = tmp_path / "run"
    cfg = RunConfig(preset=tiny_preset(tower_pretrain_epochs=3, augment_shift=1), out=run, purpose="mpm",
                    vocabulary_hash=vocabulary_hash(), progress=False, max_steps=1, tokenizer_corpus=list(VOCABULARY))

    def tower_after(epochs: int, state_dir=None):
        mllm = new_model(cfg, samples)
        summary = pretrain_tower(mllm, samples, epochs, seed=0, shift=1, progress=False, state_dir=state_dir)
        return vision_tower(mllm.model).state_dict(), summary

    whole, whole_summary = tower_after(3)
    tower_after(2, run / STATE_DIR)  # stopped after two of three epochs
    assert json.loads((run / STATE_DIR / "state.json").read_text())["epochs_done"] == 2
    resumed, resumed_summary = tower_after(3, run / STATE_DIR)
    assert all(torch.equal(whole[k], resumed[k]) for k in whole) and resumed_summary == whole_summary
    # Data with other answers is refused, naming what to do.
    other = [replace(s, answer=CLASS_ANSWERS[0]) if s.answer == CLASS_ANSWERS[1] else s for s in samples]
    with pytest.raises(TowerStateError, match="--overwrite"):
        pretrain_tower(new_model(cfg, other), other, 3, progress=False, state_dir=run / STATE_DIR)
    # A run stopped in or after its pretraining, before a checkpoint, resumes with --resume (here
    # all three epochs are done: it goes on to the LLaVA); a run with neither refuses.
    result = train_mllm(replace(cfg, resume=True), samples)
    log = json.loads((run / "train_log.json").read_text())
    assert result.steps == 1 and log["tower_pretraining"] == whole_summary
    with pytest.raises(TrainingError, match="no checkpoints to resume"):
        train_mllm(replace(cfg, out=tmp_path / "empty", resume=True), samples)


def test_tower_lr_scale_gives_the_tower_its_own_rate():
    from phoenix.mllm.training import RunConfig, new_model, param_groups

    samples = class_samples(2)
    cfg = RunConfig(preset=tiny_preset(), out=Path("unused"), purpose="mpm", vocabulary_hash=vocabulary_hash(),
                    progress=False, tokenizer_corpus=list(VOCABULARY))
    mllm = new_model(cfg, samples)
    tower = {id(p) for n, p in mllm.model.named_parameters() if "vision_tower" in n}
    plain = param_groups(mllm, tiny_preset(tower_lr_scale=1.0))
    assert len(plain) == 2 and {g["lr"] for g in plain} == {tiny_preset().lr}  # as before: old checkpoints resume
    scaled = param_groups(mllm, tiny_preset(tower_lr_scale=0.1))
    rates = {id(p): g["lr"] for g in scaled for p in g["params"]}
    assert len(rates) == sum(1 for p in mllm.model.parameters() if p.requires_grad)
    assert all(rates[i] == pytest.approx(tiny_preset().lr * 0.1) for i in tower)
    assert all(lr == tiny_preset().lr for i, lr in rates.items() if i not in tower)


def test_a_fresh_unpretrained_tower_trains_at_the_full_rate(tmp_path):
    from phoenix.mllm.training import RunConfig, train_mllm

    cfg = RunConfig(preset=tiny_preset(tower_lr_scale=0.1, tower_pretrain_epochs=0), out=tmp_path / "run", purpose="mpm",
                    vocabulary_hash=vocabulary_hash(), progress=False, max_steps=1, tokenizer_corpus=list(VOCABULARY))
    train_mllm(cfg, class_samples(2))
    state = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert state["preset"]["tower_lr_scale"] == 1.0  # what the run used, so --resume rebuilds the same groups


def _mllm_imports() -> dict[str, set[str]]:
    """Every phoenix.mllm module -> the phoenix.mllm modules it imports, at its top or inside a function."""
    import ast

    root = Path(__file__).resolve().parents[1] / "phoenix" / "mllm"
    modules = {f"phoenix.mllm.{p.stem}": p for p in root.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                found.add(node.module)
                found.update(f"{node.module}.{alias.name}" for alias in node.names)  # from phoenix.mllm import x
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_the_mllm_modules_import_each_other_without_cycles():
    graph = _mllm_imports()
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, "import cycle: " + " -> ".join(path[path.index(name):] + (name,))
        if name in done:
            return
        for other in sorted(graph[name]):
            visit(other, path + (name,))
        done.add(name)

    for name in sorted(graph):
        visit(name, ())
    assert "phoenix.mllm.training" not in graph["phoenix.mllm.tower_pretraining"]


def test_the_training_module_keeps_the_names_its_callers_import():
    import phoenix.mllm.training as training

    for name in ("RunConfig", "Sample", "TrainPreset", "TrainResult", "TrainingError", "saved_preset", "train_mllm",
                 "encode_samples", "collate", "epoch_order", "evaluate_loss", "lr_factor", "plot_loss_curve",
                 "new_model", "param_groups", "IGNORE", "STATE_FILE"):
        assert hasattr(training, name), name


def test_the_tensor_normalisation_is_the_twin_of_the_transform():
    transform = ImageTransform(32)
    images = [class_image(k, rng=np.random.default_rng(k)) for k in range(4)]
    batch = transform.uint8_batch(images)
    assert batch.dtype == torch.uint8 and batch.shape == (4, 32, 32, 3)
    torch.testing.assert_close(transform.normalise(batch), transform(images))
