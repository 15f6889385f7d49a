"""MPTF-Net (SPEC 4): configuration, network, checkpoints and TorchScript export.

``torch`` is imported by the submodules; import this package only where the network is used.
"""

from __future__ import annotations

from .config import ModelConfig
from .export import (
    LoadedModel,
    ModelFileError,
    export_torchscript,
    load_checkpoint,
    load_model,
    model_from_checkpoint,
    network_weights,
    save_checkpoint,
)
from .network import MPTFNet

__all__ = [
    "ModelConfig",
    "MPTFNet",
    "export_torchscript",
    "load_model",
    "LoadedModel",
    "ModelFileError",
    "save_checkpoint",
    "load_checkpoint",
    "model_from_checkpoint",
    "network_weights",
]
