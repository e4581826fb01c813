"""Checkpoints written atomically: a killed job never leaves a half-written ``last.ckpt``.

Lightning's ``TorchCheckpointIO`` serialises the checkpoint in memory and then writes it over the
target file; a SIGKILL during that write leaves a truncated file under the checkpoint's name, and
``--ckpt_path .../last.ckpt`` then fails. :class:`AtomicCheckpointIO` writes into a temporary file
of the same folder and ``os.replace``-s it (:func:`coirl.atomic.atomic_write_bytes`): the previous
checkpoint stays readable until the new one is complete. ``coirl fit`` installs it on the trainer's
strategy (``coirl.lightning_cli.CoIRLCLI.before_fit``) unless the config names its own plugin.
"""

from __future__ import annotations

import io
from typing import Any

import torch
from fsspec.implementations.local import LocalFileSystem
from lightning.fabric.utilities.cloud_io import get_filesystem
from lightning.pytorch.plugins.io import TorchCheckpointIO

from coirl.atomic import atomic_write_bytes


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose local saves are temporary file + ``os.replace``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO.save_checkpoint takes no storage_options, got {storage_options!r}")
        if not isinstance(get_filesystem(path), LocalFileSystem):
            return super().save_checkpoint(checkpoint, path)  # remote stores: Lightning's own write
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        atomic_write_bytes(path, buf.getvalue())
