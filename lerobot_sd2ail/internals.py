"""Every use of a private part of lerobot, gymnasium or torch, in one place.

Each function names the release it was written for (`WRITTEN_FOR`); `tests/test_internals.py` checks each internal
against the installed release and fails with a message naming the function to update when one has moved.

- lerobot-train and lerobot-eval hand the policy only its own config and the dataset's metadata; the run's
  `TrainPipelineConfig` (`--steps`, `--seed`, `--dataset.episodes`, `--env.*`, `--resume`), its last evaluation and
  the training loop's optimizer/processors (for a checkpoint written on a signal) are locals of lerobot's `train()`
  and `eval_main()`, read from the caller's frames.
- `PreTrainedPolicy._load_as_safetensor` is lerobot's loading hook (made strict here).
- lerobot's dataset writer maps every saved episode through `embed_images`, a no-op without image features.
- gymnasium's `TimeLimit` keeps its episode clock in `_elapsed_steps` (saved for an exact resume).
- torch names the CPU's native bf16 support only in private `torch.cpu._is_*` probes.
- oneDNN's float32 linear on strided CPU tensors is torch's private `torch.ops.mkldnn._linear_pointwise`.
- lerobot-train writes the policy of a checkpoint to `checkpoints/<step>/pretrained_model/`.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

WRITTEN_FOR = {"lerobot": "0.4.4", "gymnasium": "1.4.0", "torch": "2.10"}
TRAIN_LOOP_LOCALS = ("optimizer", "lr_scheduler", "preprocessor", "postprocessor", "step")  # lerobot_train.train
CPU_BF16_PROBES = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # torch.cpu
PRETRAINED_MODEL_DIR = "pretrained_model"  # lerobot.utils.constants.PRETRAINED_MODEL_DIR

T = TypeVar("T")


def _caller_local(match: Callable[[dict[str, Any]], Any]) -> Any:
    """The first non-None `match(frame.f_locals)` walking out from the caller of this module's function."""
    frame: FrameType | None = sys._getframe(2)
    while frame is not None:
        found = match(frame.f_locals)
        if found is not None:
            return found
        frame = frame.f_back
    return None


def train_pipeline_config() -> Any:
    """The `TrainPipelineConfig` of the lerobot-train call up the stack (local `cfg` of `lerobot_train.train`)."""
    from lerobot.configs.train import TrainPipelineConfig

    return _caller_local(lambda f: f["cfg"] if isinstance(f.get("cfg"), TrainPipelineConfig) else None)


def caller_env_config() -> Any:
    """The `EnvConfig` of the lerobot-train or lerobot-eval call up the stack (`cfg.env` of `train` / `eval_main`)."""
    from lerobot.envs.configs import EnvConfig

    def env(f: dict[str, Any]) -> Any:
        found = getattr(f.get("cfg"), "env", None)
        return found if isinstance(found, EnvConfig) else None

    return _caller_local(env)


def train_loop_eval_info() -> dict | None:
    """lerobot-train's most recent evaluation (local `eval_info` of `train`), None before the first one."""
    return _caller_local(lambda f: f["eval_info"] if isinstance(f.get("eval_info"), dict)
                         and "overall" in f["eval_info"] else None)


def train_loop_locals() -> dict[str, Any] | None:
    """`optimizer`, `lr_scheduler`, `preprocessor`, `postprocessor` and `step` of lerobot-train's loop, if running."""
    required = set(TRAIN_LOOP_LOCALS) - {"lr_scheduler"}
    return _caller_local(lambda f: {k: f.get(k) for k in TRAIN_LOOP_LOCALS} if required <= f.keys() else None)


def loads_with(load: Callable[[Any, str, str], Any]) -> Callable[[type[T]], type[T]]:
    """Class decorator: the policy's `PreTrainedPolicy._load_as_safetensor(cls, model, model_file, map_location,
    strict)` hook calls `load(model, model_file, map_location)`, whatever `strict` lerobot asks for."""

    def _load_as_safetensor(cls, model: Any, model_file: str, map_location: str, strict: bool) -> Any:
        return load(model, model_file, map_location)

    def decorate(policy_class: type[T]) -> type[T]:
        policy_class._load_as_safetensor = classmethod(_load_as_safetensor)
        return policy_class

    return decorate


@contextmanager
def without_image_embedding() -> Iterator[None]:
    """Skip lerobot's per-frame `lerobot_dataset.embed_images` pass (~3 ms a frame) while saving episodes of a
    dataset without image features, where it returns the rows unchanged."""
    from lerobot.datasets import lerobot_dataset

    original = lerobot_dataset.embed_images
    lerobot_dataset.embed_images = lambda dataset: dataset
    try:
        yield
    finally:
        lerobot_dataset.embed_images = original


def _time_limit(env: Any) -> Any:
    import gymnasium as gym

    while not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env
    return env


def elapsed_steps(env: Any) -> int:
    """Steps of the current episode counted by the env's `TimeLimit` wrapper."""
    return int(_time_limit(env)._elapsed_steps or 0)


def set_elapsed_steps(env: Any, steps: int) -> None:
    """Set the `TimeLimit` wrapper's episode clock (an exact resume mid-episode)."""
    _time_limit(env)._elapsed_steps = int(steps)


def cpu_has_native_bf16() -> bool:
    """Whether this CPU runs bfloat16 matmuls natively (AVX512-BF16 or AMX), per torch's private CPU probes."""
    import torch

    return any(getattr(torch.cpu, probe, lambda: False)() for probe in CPU_BF16_PROBES)


def has_onednn_linear() -> bool:
    """Whether this torch build has oneDNN's linear op (`onednn_linear`)."""
    import torch

    return hasattr(torch.ops.mkldnn, "_linear_pointwise")


def onednn_linear(x: Any, weight: Any, bias: Any) -> Any:
    """x W^T + b through oneDNN (float32 CPU matrices; x and W of any strides, b made contiguous: the op misreads a
    strided bias; no autograd of its own)."""
    import torch

    bias = None if bias is None else bias.contiguous()
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


def is_training_checkpoint(directory: Path | str) -> bool:
    """Whether lerobot-train is saving the policy of a checkpoint into `directory` (not a user's save)."""
    return Path(directory).name == PRETRAINED_MODEL_DIR


def policy_dir(path: Path) -> Path:
    """The policy folder of a lerobot-train checkpoint folder, or `path` itself."""
    return path / PRETRAINED_MODEL_DIR if (path / PRETRAINED_MODEL_DIR).is_dir() else path
