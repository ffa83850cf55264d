"""Scale presets for training an MLLM: `cpu` (a small LLaVA built from configs, trained from
scratch on 2 cores) and `paper` (LoRA on a user-given LLaVA-1.5-7B checkpoint, on GPUs)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace


@dataclass(frozen=True)
class SmallModelSize:
    """Sizes of the small LLaVA the `cpu` preset builds from configs."""

    image_size: int = 64
    # 8 px patches (64 tokens) and a 4-layer tower: on held-out Lift/Stack frames this beat
    # 16 px patches with a bigger LM at equal steps; the LM's job (read the image, write one
    # of 37 sentences) needs little depth, so it is the smaller half.
    patch_size: int = 8
    vision_hidden: int = 128
    vision_layers: int = 4
    vision_heads: int = 4
    vision_intermediate: int = 256
    # Channels of a convolutional stem in place of CLIP's patch convolution (empty: plain CLIP);
    # see phoenix.mllm.conv_stem_clip for why the cpu preset has one.
    conv_stem: tuple[int, ...] = (32, 64)
    text_hidden: int = 96
    text_layers: int = 2
    text_heads: int = 4
    text_intermediate: int = 256
    tokenizer_vocab: int = 512
    max_positions: int = 512

    @property
    def image_tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class LoraSettings:
    r: int = 128
    alpha: int = 256
    dropout: float = 0.05
    # The attention projections of every language-model block (the paper's "each transformer
    # attention block"); the regex keeps LoRA out of the CLIP tower, which has q_proj too.
    target_modules: str = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj)"
    # Trained in full next to the adapter and saved with it (the paper fine-tunes the projector).
    modules_to_save: tuple[str, ...] = ("multi_modal_projector",)


@dataclass(frozen=True)
class TrainPreset:
    name: str
    lr: float  # whole model (full training) or the LoRA weights
    projector_lr: float | None = None  # a separate rate for the projector (LoRA runs)
    epochs: int = 5
    batch_size: int = 16  # global batch: per-device batch x accumulation x processes
    micro_batch_size: int = 16
    weight_decay: float = 0.0
    warmup_fraction: float = 0.03
    dtype: str = "float32"
    gradient_checkpointing: bool = False
    lora: LoraSettings | None = None
    small_model: SmallModelSize | None = None  # build from configs instead of loading a base
    checkpoint_every: int = 200  # optimizer steps between resumable checkpoints
    augment_shift: int = 0  # random image shift in pixels (small models overfit ~1k frames)
    # Epochs of classifier pretraining of a freshly built vision tower (phoenix.mllm.tower_pretraining).
    tower_pretrain_epochs: int = 0
    # Learning rate of the vision tower in the LLaVA stage, as a fraction of `lr` (full training
    # only): below 1 keeps a pretrained tower's features while the projector and LM learn to read them.
    tower_lr_scale: float = 1.0
    max_answer_tokens: int = 48
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, raw: dict) -> "TrainPreset":
        """The inverse of `to_json` (a run's saved preset, e.g. to resume it as it was started)."""
        raw = dict(raw)
        if raw.get("lora") is not None:
            lora = dict(raw["lora"])
            raw["lora"] = LoraSettings(**{**lora, "modules_to_save": tuple(lora.get("modules_to_save", ()))})
        if raw.get("small_model") is not None:
            small = dict(raw["small_model"])
            small["conv_stem"] = tuple(small.get("conv_stem", ()))
            raw["small_model"] = SmallModelSize(**small)
        return cls(**raw)

    def with_overrides(self, **overrides) -> "TrainPreset":
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


CPU = TrainPreset(
    name="cpu",
    lr=2e-3,
    epochs=4,
    batch_size=32,
    micro_batch_size=32,
    weight_decay=0.05,
    warmup_fraction=0.05,
    small_model=SmallModelSize(),
    checkpoint_every=100,
    augment_shift=3,
    # 8 classifier epochs of the tower, then 4 LLaVA epochs with the tower at a tenth of the rate:
    # 69.9% held-out on ds_more_s2, against 53.7% with the tower at the full rate (which undoes
    # much of its pretraining) and 52.2% from 16 LLaVA epochs alone (docs/benchmarks.md).
    tower_pretrain_epochs=8,
    tower_lr_scale=0.1,
)

PAPER = TrainPreset(
    name="paper",
    lr=1e-4,
    projector_lr=1e-5,
    epochs=5,
    batch_size=16,
    micro_batch_size=4,
    warmup_fraction=0.03,
    dtype="bfloat16",
    gradient_checkpointing=True,
    lora=LoraSettings(),
    checkpoint_every=500,
)

PRESETS: dict[str, TrainPreset] = {"cpu": CPU, "paper": PAPER}


def get_preset(name: str) -> TrainPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
