"""The one device rule of the toolkit: ``auto`` -> ``cuda`` when a GPU is usable, else ``cpu``."""

from __future__ import annotations

from endomix.errors import InputError


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when a GPU is usable, else ``cpu``; anything else as given (checked).

    Asking for ``cuda`` (or ``cuda:N``) on a machine where torch sees no GPU is a user error.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device} was asked for, but torch sees no CUDA GPU; use --device cpu (or auto)")
    return device
