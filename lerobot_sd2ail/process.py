"""Process-wide settings a training run applies when it starts (never on import), each behind a config switch.

- `--policy.torch_threads` (default 1; unset leaves torch's choice): this RL is update-bound, and two one-thread runs
  on two cores do more work than one two-thread run.
- `--policy.tune_allocator` (default on): glibc's malloc keeps freed activations instead of returning them to the OS.
- `--policy.checkpoint_on_signal` (default on): SIGINT/SIGTERM finish the update, write a checkpoint and exit
  (`signals.SignalCheckpointer`).
- MUJOCO_GL is chosen by platform when the first env renders (`envs.prepare_rendering`), not here.
"""

from __future__ import annotations

import ctypes
import functools
import logging

import torch

logger = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters


@functools.cache
def libc() -> ctypes.CDLL | None:
    """glibc, loaded on first use; None off glibc."""
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def tune_allocator() -> None:
    """Keep freed activations in glibc's heap instead of returning them to the OS.

    An SD2AIL update allocates and frees ~15 MB of activations; with glibc's defaults that memory is unmapped and
    page-faulted back in on every call (~3700 faults, ~30% of a diffusion confidence pass). No-op off glibc.
    """
    glibc = libc()
    if glibc is None:
        return
    glibc.mallopt(_M_MMAP_THRESHOLD, 32 * 2**20)  # blocks below 32 MiB come from the heap, not mmap
    glibc.mallopt(_M_TRIM_THRESHOLD, 512 * 2**20)  # keep up to 512 MiB of free heap before trimming


def apply_training_settings(torch_threads: int | None, allocator: bool) -> None:
    """Threads and allocator for a training process (signal handling is the run's, see `signals`)."""
    if torch_threads:
        torch.set_num_threads(torch_threads)
    if allocator:
        tune_allocator()
