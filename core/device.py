"""Choose the torch device a pipeline runs on ('cpu' or 'cuda')."""
from __future__ import annotations

from .errors import InputError

DEVICES = ("cpu", "cuda")


def torch_device(name: str = "cpu"):
    """Return a ``torch.device``; 'cuda' without a usable GPU is an InputError, not a silent fallback."""
    import torch

    if name not in DEVICES:
        raise InputError(f"device '{name}' is not supported; use one of {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("device 'cuda' was requested but no CUDA GPU is available to PyTorch; set device to 'cpu'")
    return torch.device(name)
