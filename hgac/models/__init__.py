"""HGACNet and baselines: configs, blocks and the model factory.

    >>> from hgac.models import create_model, list_models
    >>> model = create_model("hgacnet-cpu")          # doctest: +SKIP
    >>> out = model(partial, rgb)                    # doctest: +SKIP
    >>> out["completion"].shape                      # doctest: +SKIP
    torch.Size([B, 2048, 3])
    >>> trained = create_model("hgacnet-cpu", pretrained=True)  # the shipped weights  # doctest: +SKIP
"""

from .builder import build_model, list_models, model_config_for, resolve_config
from .checkpoint import CheckpointError, load_model
from .config import HGACNetConfig, get_config, list_configs, register_config
from .decoder import AttentionDecoder, DecoderBranch
from .factory import create_model
from .hga_encoder import GraphAttentionDownsampling, GraphDescriptor, HGAEncoder, PositionalEncoding, SharedMLP
from .hgacnet import CompletionModel, HGACNet, resample_partial
from .image_encoder import RandomImageEncoderWarning, SwinImageEncoder
from .mscf import MSCF, ContrastiveHead, CrossAttention, SelfAttention
from .pretrained import list_pretrained, pretrained_path
from .xmfnet import XMFNet

__all__ = [
    "MSCF",
    "AttentionDecoder",
    "CompletionModel",
    "ContrastiveHead",
    "CrossAttention",
    "DecoderBranch",
    "GraphAttentionDownsampling",
    "GraphDescriptor",
    "HGACNet",
    "HGACNetConfig",
    "HGAEncoder",
    "PositionalEncoding",
    "RandomImageEncoderWarning",
    "SelfAttention",
    "SharedMLP",
    "SwinImageEncoder",
    "XMFNet",
    "CheckpointError",
    "build_model",
    "create_model",
    "get_config",
    "list_configs",
    "list_models",
    "list_pretrained",
    "load_model",
    "model_config_for",
    "pretrained_path",
    "register_config",
    "resample_partial",
    "resolve_config",
]
