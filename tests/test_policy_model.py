"""The policy's networks, normalisation, samplers and checkpoint files (in-process, no training)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from phoenix.vocabulary import VOCABULARY_SIZE, vocabulary_hash
from services.policy.checkpoint import CheckpointError, CheckpointMeta, load_policy, read_meta, save_checkpoint
from services.policy.configuration import ConfigError, PolicyConfig, TrainConfig, preset
from services.policy.modeling import MotionDiffusionNet, parameter_count
from services.policy.policy import MotionDiffusionPolicy, Normalizer

torch.set_num_threads(1)


def tiny_config(**overrides) -> PolicyConfig:
    cfg, _ = preset("cpu")
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg.validate()


def norms() -> tuple[Normalizer, Normalizer]:
    action = Normalizer(np.array([-1, -1, -1, -0.5, -0.5, -0.5, -1.0]), np.array([1, 1, 1, 0.5, 0.5, 0.5, 1.0]))
    proprio = Normalizer(np.full(9, -1.0), np.full(9, 1.0))
    return action, proprio


def inputs(cfg: PolicyConfig, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (batch, cfg.history, cfg.image_size, cfg.image_size, 3), generator=g, dtype=torch.uint8)
    return images, torch.randn(batch, cfg.history, 9, generator=g), torch.randint(0, VOCABULARY_SIZE, (batch,), generator=g)


def test_presets_differ_in_size_not_in_code():
    cpu, cpu_train = preset("cpu")
    paper, paper_train = preset("paper")
    assert (cpu.history, paper.history) == (2, 5)
    assert paper.encoder == "resnet18" and cpu.encoder == "conv"
    assert paper.down_dims == (64, 128, 256) and paper.motion_dim == 512 and paper.obs_feature_dim == 512
    assert paper.inference_steps == cpu.inference_steps == 5 and paper.chunk == cpu.chunk == 4
    assert paper_train.lr == 1e-4
    small, big = parameter_count(MotionDiffusionNet(cpu)), parameter_count(MotionDiffusionNet(paper))
    assert small < 3e6 < 1.5e7 < big  # ResNet18 alone is ~11M
    with pytest.raises(ConfigError, match="preset"):
        preset("huge")


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_forward_shapes_for_both_presets(name):
    cfg, _ = preset(name)
    net = MotionDiffusionNet(cfg)
    images, proprio, motion = inputs(cfg, batch=2)
    x = torch.randn(2, cfg.chunk, cfg.action_dim)
    out = net(x, torch.tensor([3, 70]), images.permute(0, 1, 4, 2, 3).float() / 255, proprio, motion)
    assert out.shape == (2, cfg.chunk, cfg.action_dim) and torch.isfinite(out).all()


@pytest.mark.parametrize("chunk", [1, 3, 4, 5, 8])
def test_unet_handles_any_chunk_length(chunk):
    cfg = tiny_config(chunk=chunk)
    net = MotionDiffusionNet(cfg)
    obs, motion = torch.randn(2, cfg.obs_feature_dim), net.codebook(torch.tensor([1, 2]))
    assert net.denoise(torch.randn(2, chunk, 7), torch.tensor([5, 5]), obs, motion).shape == (2, chunk, 7)


def test_separate_mode_routes_motion_to_unet_blocks_and_observation_after_the_decoder():
    cfg = tiny_config(condition_mode="separate")
    net = MotionDiffusionNet(cfg)
    d = cfg.step_embed_dim
    every_block = [m for m in net.unet.modules() if hasattr(m, "film")]
    post = list(net.unet.post)
    assert post and all(b.film[1].in_features == d + cfg.obs_feature_dim for b in post)
    inner = [b for b in every_block if b not in post]
    assert inner and all(b.film[1].in_features == d + cfg.motion_dim for b in inner)

    # The observation reaches the output only through the post-decoder blocks: with those
    # blocks' FiLM zeroed, changing the observation changes nothing.
    for b in post:
        torch.nn.init.zeros_(b.film[1].weight)
        torch.nn.init.zeros_(b.film[1].bias)
    x, t, motion = torch.randn(1, 4, 7), torch.tensor([10]), net.codebook(torch.tensor([4]))
    a = net.denoise(x, t, torch.randn(1, cfg.obs_feature_dim), motion)
    b = net.denoise(x, t, torch.randn(1, cfg.obs_feature_dim), motion)
    torch.testing.assert_close(a, b)
    c = net.denoise(x, t, torch.randn(1, cfg.obs_feature_dim), net.codebook(torch.tensor([30])))
    assert not torch.allclose(a, c)  # the motion instruction still steers every block


def test_concat_mode_gives_every_block_one_global_condition():
    cfg = tiny_config(condition_mode="concat")
    net = MotionDiffusionNet(cfg)
    width = cfg.step_embed_dim + cfg.obs_feature_dim + cfg.motion_dim
    blocks = [m for m in net.unet.modules() if hasattr(m, "film")]
    assert blocks and all(b.film[1].in_features == width for b in blocks)
    # Same blocks otherwise: the ablation compares routing, not capacity layout.
    assert len(blocks) == len([m for m in MotionDiffusionNet(tiny_config()).unet.modules() if hasattr(m, "film")])


def test_normalizer_maps_min_max_to_unit_range_and_back():
    data = np.array([[0.0, 5.0, 2.0], [1.0, 7.0, 2.0], [0.5, 6.0, 2.0]])
    n = Normalizer.fit(data)
    scale, offset = (t.numpy() for t in n.torch_params())
    y = data * scale + offset
    np.testing.assert_allclose(y[:, :2].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, :2].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-6)  # a constant dimension is only centred
    np.testing.assert_allclose((y - offset) / scale, data, atol=1e-6)
    with pytest.raises(ValueError, match="normalization.action"):
        Normalizer.from_dict({"low": [0.0], "high": [1.0]}, 7, "action")


@pytest.mark.parametrize("sampler,steps", [("ddpm", 5), ("ddim", 5), ("ddim", 1), ("ddpm", 100)])
def test_predict_chunk_shapes_range_and_seeded_repeatability(sampler, steps):
    cfg = tiny_config()
    policy = MotionDiffusionPolicy(cfg, *norms()).eval()
    images, proprio, motion = inputs(cfg)
    run = lambda seed: policy.predict_chunk(images, proprio, motion, sampler=sampler, steps=steps, generator=torch.Generator().manual_seed(seed))
    a = run(1)
    assert a.shape == (2, 4, 7) and torch.isfinite(a).all()
    low, high = policy.action_norm.low, policy.action_norm.high
    assert (a.numpy() >= low - 1e-5).all() and (a.numpy() <= high + 1e-5).all()
    torch.testing.assert_close(a, run(1))
    assert not torch.allclose(a, run(2))


def test_predict_chunk_rejects_steps_beyond_the_schedule():
    cfg = tiny_config()
    policy = MotionDiffusionPolicy(cfg, *norms()).eval()
    with pytest.raises(ValueError, match="steps"):
        policy.predict_chunk(*inputs(cfg), steps=cfg.train_timesteps + 1)
    with pytest.raises(ValueError, match="sampler"):
        policy.predict_chunk(*inputs(cfg), sampler="euler")


def test_loss_is_noise_prediction_mse_and_has_gradients():
    cfg = tiny_config()
    policy = MotionDiffusionPolicy(cfg, *norms()).train()
    images, proprio, motion = inputs(cfg, batch=4)
    batch = {"images": images, "proprio": proprio, "actions": torch.rand(4, 4, 7) * 2 - 1, "motion": motion}
    loss = policy.loss(batch, torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and 0.2 < loss.item() < 5.0  # an untrained net predicts ~0: MSE near 1
    loss.backward()
    assert policy.net.codebook.weight.grad is not None and policy.net.codebook.weight.grad.abs().sum() > 0
    assert policy.net.encoder.backbone.net[0].weight.grad.abs().sum() > 0


def test_config_dict_round_trip_and_errors_name_the_field():
    cfg = tiny_config()
    assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="unknown policy config field"):
        PolicyConfig.from_dict({**cfg.to_dict(), "wings": 2})
    with pytest.raises(ConfigError, match="condition_mode"):
        PolicyConfig(condition_mode="both").validate()
    with pytest.raises(ConfigError, match="inference_steps"):
        PolicyConfig(inference_steps=0).validate()
    with pytest.raises(ConfigError, match="history"):
        PolicyConfig(history=0).validate()


# -- checkpoints --------------------------------------------------------------------------------
def save_random(tmp_path, **overrides):
    cfg = tiny_config(**overrides)
    policy = MotionDiffusionPolicy(cfg, *norms())
    meta = CheckpointMeta(policy=cfg, train=TrainConfig(), action_norm=policy.action_norm, proprio_norm=policy.proprio_norm, step=7)
    checkpoint_id = save_checkpoint(tmp_path, meta, policy.net.state_dict())
    return policy.eval(), checkpoint_id


def test_checkpoint_round_trip_gives_the_same_chunks(tmp_path):
    policy, checkpoint_id = save_random(tmp_path, condition_mode="concat", history=3)
    loaded, meta = load_policy(tmp_path)
    assert meta.checkpoint_id == checkpoint_id and checkpoint_id.startswith("cpu-")
    assert meta.policy.condition_mode == "concat" and meta.policy.history == 3 and meta.step == 7
    images, proprio, motion = inputs(meta.policy)
    g = lambda: torch.Generator().manual_seed(3)
    torch.testing.assert_close(
        policy.predict_chunk(images, proprio, motion, generator=g()), loaded.predict_chunk(images, proprio, motion, generator=g())
    )
    raw = json.loads((tmp_path / "config.json").read_text())
    assert raw["vocabulary_hash"] == vocabulary_hash() and raw["normalization"]["action"]["low"][3] == -0.5
    # No pickle anywhere: only JSON and safetensors (whose header is JSON).
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]
    header_len = int.from_bytes((tmp_path / "model.safetensors").read_bytes()[:8], "little")
    json.loads((tmp_path / "model.safetensors").read_bytes()[8 : 8 + header_len])


def test_a_different_vocabulary_hash_is_refused_clearly(tmp_path):
    save_random(tmp_path)
    raw = json.loads((tmp_path / "config.json").read_text())
    raw["vocabulary_hash"] = "0123456789abcdef"
    (tmp_path / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="vocabulary hash '0123456789abcdef'.*Retrain"):
        load_policy(tmp_path)


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda d: (d / "config.json").unlink(), "config.json not found"),
        (lambda d: (d / "config.json").write_text("{not json"), "not valid JSON"),
        (lambda d: (d / "model.safetensors").unlink(), "model.safetensors not found"),
        (lambda d: (d / "model.safetensors").write_bytes(b"\x00" * 64), "does not match|model.safetensors"),
        (lambda d: _edit(d, lambda raw: raw["policy"].update(down_dims=[64, 128, 256])), "does not match its config.json"),
        (lambda d: _edit(d, lambda raw: raw.pop("normalization")), "incomplete or invalid"),
        (lambda d: _edit(d, lambda raw: raw.update(format="other/9")), "format"),
    ],
)
def test_broken_checkpoints_get_a_clear_error(tmp_path, damage, message):
    save_random(tmp_path)
    damage(tmp_path)
    with pytest.raises(CheckpointError, match=message):
        load_policy(tmp_path)


def _edit(directory, change):
    raw = json.loads((directory / "config.json").read_text())
    change(raw)
    (directory / "config.json").write_text(json.dumps(raw))


def test_not_a_checkpoint_directory(tmp_path):
    with pytest.raises(CheckpointError, match="not a directory"):
        read_meta(tmp_path / "missing")


@pytest.mark.parametrize("mode", ["separate", "concat"])
def test_precomputed_film_schedule_equals_step_by_step_denoising(mode):
    cfg = tiny_config(condition_mode=mode)
    net = MotionDiffusionNet(cfg).eval()
    obs, motion = torch.randn(3, cfg.obs_feature_dim), net.codebook(torch.tensor([1, 7, 30]))
    timesteps = torch.tensor([80, 60, 40, 20, 0])
    x = torch.randn(3, 4, 7)
    with torch.no_grad():
        for t, film in zip(timesteps, net.film_schedule(timesteps, obs, motion)):
            torch.testing.assert_close(net.unet(x, films=film), net.denoise(x, t.expand(3), obs, motion))


def test_traced_inference_gives_the_same_chunks_as_eager_at_every_batch_size():
    cfg = tiny_config()
    policy = MotionDiffusionPolicy(cfg, *norms()).eval()
    g = lambda n: [torch.Generator().manual_seed(5 + i) for i in range(n)]
    batches = {b: inputs(cfg, batch=b, seed=b) for b in (1, 3)}
    eager = {(b, s): policy.predict_chunk(*batches[b], sampler=s, generator=g(b)) for b in batches for s in ("ddim", "ddpm")}
    assert policy.enable_fast_inference()
    info = policy.fast_inference_info()
    assert info["unet"] and info["frame_encoder"] and info["observation_head"] and info["samplers"] == ["ddim/5"]
    for (b, s), chunk in eager.items():  # DDIM runs the traced whole sampler, DDPM its eager loop on the traced U-Net
        torch.testing.assert_close(policy.predict_chunk(*batches[b], sampler=s, generator=g(b)), chunk, rtol=1e-4, atol=1e-5)
    images, proprio, motion = batches[3]
    features = policy.encode_frames(images.reshape(-1, *images.shape[2:])).reshape(3, cfg.history, -1)
    torch.testing.assert_close(policy.predict_chunk(None, proprio, motion, generator=g(3), frame_features=features),
                               eager[(3, "ddim")], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("length", [1, 2, 4])
def test_tap_trimmed_convolutions_match_the_full_kernel(length):
    from services.policy.tracing import TapTrimmedConv1d, tap_trimmed

    conv = torch.nn.Conv1d(8, 6, 5, padding=2)
    x = torch.randn(3, 8, length)
    torch.testing.assert_close(TapTrimmedConv1d(conv)(x), conv(x), rtol=1e-5, atol=1e-6)
    assert not TapTrimmedConv1d.applies(torch.nn.Conv1d(8, 8, 3, 2, 1))  # strided: left alone
    net = MotionDiffusionNet(tiny_config())
    trimmed = tap_trimmed(net.unet)
    assert any(isinstance(m, TapTrimmedConv1d) for m in trimmed.modules())
    assert not any(isinstance(m, TapTrimmedConv1d) for m in net.unet.modules())  # the original is untouched


