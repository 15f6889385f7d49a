"""MPTF-Net: configuration, network, checkpoints and TorchScript export.

``torch`` is imported by the submodules; import this package only where the network is used.
"""

from __future__ import annotations

from mptf_ros.model.config import ModelConfig
from mptf_ros.model.export import (
    LoadedModel,
    ModelFileError,
    export_torchscript,
    load_checkpoint,
    load_model,
    model_from_checkpoint,
    network_weights,
    save_checkpoint,
)
from mptf_ros.model.network import MPTFNet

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
