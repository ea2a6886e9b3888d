"""The ``image`` section of the run configuration, and the image-data defaults of the
other sections (paper appendix "Reward learning from pixel data").

:class:`ImageConfig` holds the settings only image data read: the reward model, the
encoder and its weights, frame stacking, pooling, the encoder's self-supervised
pretraining and the warm-up fine-tuning. A config whose ``image`` section holds its
defaults writes no ``image`` table (``config.json`` of a state run is as it was).

**Image-data defaults** (:func:`image_defaults`). On image data the paper uses 150
warm-up pairs, segments of 10 steps, a 2×256 head and a random subspace of d = 500 over the
head; a setting left at its state-task default takes that value there: ``warmup`` 8 → 150,
``segment_length`` 50 → 10, and, with the conv model, ``hidden`` 64,64 → 256,256 and the
EKF's ``subspace`` / ``subspace_dim`` (when not given as options) → random / 500. Since
2026-12-25 the EKF on frames also gets θ*'s output-scale direction (``scale_direction`` /
``scale_layers`` → true / last, unless either is given) where θ* is the fine-tuned head:
the last subspace direction is that head's output layer, so the filter learns a
temperature for a head which 150 pairs leave overconfident (BENCHMARKS.md, "Pixels"; with
``finetune_steps`` 0 or ``head_fit`` warmup θ* is the filter's own warm-up fit and the
direction stays off, as on state data). The state data's option defaults (``refit20``:
PreferenceEKF re-fits its subspace every 20 labels) were chosen without frames, so a frames
run keeps the paper's (``option_defaults`` → paper: the fixed subspace around θ*). Any other
value is kept;
``--no-image-defaults`` keeps the state defaults too. The values a
run used are recorded under ``resolved.image.defaults_applied`` in ``config.json``, and a
run directory resumes and loads with the defaults it recorded, so a run made before an image
default existed keeps the behaviour it was made with; a sweep folder records the table of
image defaults it was made with (:data:`ADDED_IMAGE_DEFAULTS`: a folder without the record
predates them). The annotation app fine-tunes nothing, so its stores never get the
output-scale direction.
``--model mlp`` on a built-in pixel task learns from the state vectors of the same steps
(the state twin) with the same pairs and labels (the task defaults apply; the model
defaults do not).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..common.fields import ConfigError, check, setting

__all__ = ["ImageConfig", "REWARD_MODELS", "IMAGE_DEFAULTS", "ADDED_IMAGE_DEFAULTS", "image_default_table", "image_defaults",
           "uses_frames"]

REWARD_MODELS = ("auto", "conv", "mlp")
#: Setting → (its state-task default, its image-data default); the model settings apply
#: to the conv model only.
IMAGE_DEFAULTS: dict[str, tuple[Any, Any]] = {
    "warmup": (8, 150), "segment_length": (50, 10), "hidden": ((64, 64), (256, 256)),
    "subspace": ("svd", "random"), "subspace_dim": (200, 500),
    "scale_direction": (False, True), "scale_layers": ("all", "last"),
    "option_defaults": ("refit20", "paper"),
}
#: Image defaults added after the first pixel runs: a record of image defaults made before
#: them (a sweep folder's, :func:`image_default_table`) does not hold them.
ADDED_IMAGE_DEFAULTS = ("scale_direction", "scale_layers", "option_defaults")
_EKF_OPTIONS = ("subspace", "subspace_dim", "scale_direction", "scale_layers")
#: θ*'s output-scale direction: applied together (given either, neither default applies) and
#: for θ* = the fine-tuned head only (not ``--finetune-steps 0`` or ``--head-fit warmup``, where θ*
#: is the filter's own warm-up fit, as on state data: measured worse there)
_SCALE_OPTIONS = ("scale_direction", "scale_layers")
_TASK_SETTINGS = ("warmup", "segment_length")


def _encoders():
    from ..maths.image_encoder import ENCODERS

    return sorted(ENCODERS)


def _poolings():
    from ..maths.image_model import POOLINGS

    return POOLINGS


@dataclass(frozen=True)
class ImageConfig:
    """Settings of image data (module docstring; docs/pixels.md)."""

    model: str = setting("auto", choices=REWARD_MODELS, help="Reward model: conv (frames → encoder → head), mlp (state "
                         "vectors; on a built-in pixel task its state twin) or auto (conv on image data, mlp otherwise).")
    encoder: str = setting("conv", choices=_encoders, help="Image encoder: conv (CPU-sized, 3.5 MFLOP a frame) or resnet18 (the paper's).")
    encoder_weights: str | None = setting(None, help="Encoder weights file (.npz or .safetensors; docs/pixels.md names the "
                                          "parameters); default: pretrained on the dataset's own frames (--pretrain-steps).")
    encoder_channels: tuple[int, ...] = setting((16, 32, 32), ge=1, help="conv encoder: channels of its three convolutions.")
    embed_dim: int = setting(256, ge=1, help="conv encoder: embedding size (resnet18: 512).")
    frame_stack: int = setting(3, ge=1, help="Frames the encoder sees per step (the frame and the ones before it).")
    pooling: str = setting("sum", choices=_poolings, help="sum: per-frame rewards summed over the segment; mean: the "
                           "paper's head on the segment's mean embedding.")
    pretrain_steps: int = setting(1500, ge=0, help="Self-supervised pretraining steps of the encoder on the dataset's frames "
                                  "(temporal contrastive; 0: random initialisation); cached per dataset and encoder.")
    pretrain_batch: int = setting(64, ge=2, help="Pretraining: anchor frames per step.")
    pretrain_lr: float = setting(1e-3, gt=0.0, help="Pretraining: Adam learning rate.")
    finetune_steps: int = setting(300, ge=0, help="Warm-up fine-tuning steps of the whole model (the paper: 3,000); 0: the "
                                  "pretrained backbone is frozen as it is and the method fits the head.")
    finetune_batch: int = setting(16, ge=1, help="Fine-tuning minibatch (pairs, drawn with replacement).")
    finetune_lr: float = setting(3e-4, gt=0.0, help="Fine-tuning learning rate (the paper: 1e-4 with sgd).")
    finetune_optimizer: str = setting("adam", choices=("adam", "sgd"), help="Fine-tuning optimiser: adam or sgd (the paper's, "
                                      "momentum 0.9).")
    head_fit: str = setting("finetuned", choices=("finetuned", "warmup"), help="PreferenceEKF's θ* on image data: "
                            "finetuned (the head of the fine-tuning: the paper's) or warmup (the filter's own warm-up SGD on "
                            "the embedded warm-up pairs from a fresh head, as on state data; measured worse on the reported "
                            "pixel tasks, BENCHMARKS.md).")
    image_defaults: bool = setting(True, help="Image data: settings left at their state default take the image default "
                                   "(warm-up 150, segments of 10, head 256,256, random subspace d = 500, the EKF's "
                                   "output-scale direction).")
    embed_chunk: int = setting(256, ge=1, help="Frame stacks per batch when embedding (memory only).")

    def __post_init__(self) -> None:
        check(self, "image")
        if len(self.encoder_channels) != 3:
            raise ConfigError(f"image.encoder_channels={self.encoder_channels}: the conv encoder has three convolutions")


def uses_frames(config: Any, is_image: bool) -> bool:
    """Whether a run on this data learns from frames (the conv model)."""
    model = config.image.model
    if model == "conv" and not is_image:
        raise ConfigError(f"model=conv: {config.task.dataset} has no frames; the conv model needs image data")
    return is_image and model in ("auto", "conv")


def _as_json(value: Any) -> Any:
    """A setting's value as ``config.json`` spells it (a tuple as a list)."""
    return list(value) if isinstance(value, tuple) else value


def image_default_table(legacy: bool = False) -> dict[str, Any]:
    """``{setting: image default}`` of :data:`IMAGE_DEFAULTS` (JSON-ready; the form
    :func:`image_defaults` takes as ``recorded``); ``legacy``: without
    :data:`ADDED_IMAGE_DEFAULTS`, the table before they existed."""
    return {k: _as_json(v) for k, (_, v) in IMAGE_DEFAULTS.items()
            if not (legacy and k in ADDED_IMAGE_DEFAULTS)}


def image_defaults(config: Any, is_image: bool, recorded: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """``(effective config, {setting: value applied})`` on image data (module docstring);
    ``(config, {})`` otherwise. ``recorded``: the ``defaults_applied`` of a run directory,
    for resuming or loading it: exactly the defaults it recorded apply, so a run made before
    an image default existed keeps the behaviour it was made with (or the
    :func:`image_default_table` a sweep folder recorded: only those defaults exist)."""
    if not is_image or not config.image.image_defaults:
        return config, {}
    frames = uses_frames(config, is_image)
    changes: dict[str, Any] = {}
    for name, (state_default, image_default) in IMAGE_DEFAULTS.items():
        if recorded is not None:
            if name not in recorded:
                continue
            image_default = tuple(recorded[name]) if isinstance(recorded[name], list) else recorded[name]
        if name not in _TASK_SETTINGS and not frames:
            continue
        if name in _SCALE_OPTIONS and (config.image.finetune_steps == 0 or config.image.head_fit != "finetuned"
                                       or set(_SCALE_OPTIONS) & set(config.method.options)):
            continue
        if name in _EKF_OPTIONS:
            if config.method.name != "ekf" or name in config.method.options:
                continue
            changes[f"method.options.{name}"] = image_default
        elif config.get(name) == state_default:
            changes[name] = image_default
    if not changes:
        return config, {}
    applied = {k.split(".")[-1]: _as_json(v) for k, v in changes.items()}
    return config.replace(**changes), applied
