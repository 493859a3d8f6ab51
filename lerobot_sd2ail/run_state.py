"""What an online run writes beside a lerobot-train checkpoint for an exact resume, and its own RNG streams."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from lerobot_sd2ail.errors import CheckpointError

STATE_DIR = "sd2ail_state"  # beside pretrained_model/ and training_state/; never pushed to the Hub
STATE_TENSORS = "buffers.safetensors"
STATE_SCALARS = "state.json"


@dataclass
class RunRNG:
    """The run's own torch RNG streams, apart from the global ones lerobot's dataloader draws from: the CPU's and, for
    a run on an accelerator, that device's."""

    cpu: Tensor
    device: torch.device
    accelerator: Tensor | None = None

    @classmethod
    def seeded(cls, seed: int, device: torch.device | str) -> RunRNG:
        device = torch.device(device)
        accelerator = None if device.type == "cpu" else torch.Generator(device=device).manual_seed(seed).get_state()
        return cls(torch.Generator().manual_seed(seed).get_state(), device, accelerator)

    @contextmanager
    def active(self) -> Iterator[None]:
        """Run a block on these streams, leaving the global ones untouched."""
        module = None if self.accelerator is None else torch.get_device_module(self.device)
        outer = torch.get_rng_state(), module.get_rng_state(self.device) if module else None
        torch.set_rng_state(self.cpu)
        if module:
            module.set_rng_state(self.accelerator, self.device)
        try:
            yield
        finally:
            self.cpu = torch.get_rng_state()
            torch.set_rng_state(outer[0])
            if module:
                self.accelerator = module.get_rng_state(self.device)
                module.set_rng_state(outer[1], self.device)

    def state_dict(self) -> dict[str, Tensor]:
        tensors = {"rng_state": self.cpu.clone()}
        if self.accelerator is not None:
            tensors["rng_state_accelerator"] = self.accelerator.clone()
        return tensors

    def load_state_dict(self, tensors: dict[str, Tensor]) -> None:
        saved_on_accelerator = "rng_state_accelerator" in tensors
        if saved_on_accelerator != (self.accelerator is not None):
            written = "an accelerator" if saved_on_accelerator else "the CPU"
            raise ValueError(f"the state was written by a run on {written}; this run is on {self.device}: resume on "
                             "the same kind of device")
        self.cpu = tensors["rng_state"].clone()
        if saved_on_accelerator:
            self.accelerator = tensors["rng_state_accelerator"].clone()


def save_state(directory: Path, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
    """Write buffers (safetensors) and counters (JSON) atomically enough: tensors first, then the JSON."""
    directory.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(directory / STATE_TENSORS))
    (directory / STATE_SCALARS).write_text(json.dumps(scalars))


def check_state_files(directory: Path) -> None:
    """A clear error if the files `save_state` writes are not in `directory`."""
    if not (directory / STATE_TENSORS).is_file() or not (directory / STATE_SCALARS).is_file():
        raise CheckpointError(
            f"cannot resume exactly: {directory} lacks {STATE_TENSORS}/{STATE_SCALARS} (buffers and env state)"
        )


def load_state(directory: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Read what `save_state` wrote; a clear error if it is missing or corrupted."""
    check_state_files(directory)
    tensor_file, scalar_file = directory / STATE_TENSORS, directory / STATE_SCALARS
    try:
        return load_file(str(tensor_file)), json.loads(scalar_file.read_text())
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"corrupted SD2AIL training state in {directory}: {e}") from e
