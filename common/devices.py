"""The one place a device name becomes a `torch.device`."""

from __future__ import annotations

import re

from common.distributed import Dist
from common.errors import ConfigError

DEVICE_NAMES = "auto | cpu | cuda | cuda:N"
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device_name(name: str) -> str:
    """`name` if it is a device this program runs on, else a ConfigError naming the choices."""
    if not _DEVICE.match(name):
        raise ConfigError(f"unknown device {name!r}: choose {DEVICE_NAMES}")
    return name


def resolve_device(name: str):
    """auto -> cuda if available, else cpu; a bare cuda is this process's GPU, LOCAL_RANK under torchrun (so
    the ranks of a cache build, a training or an evaluation do not all land on GPU 0)."""
    import torch

    if check_device_name(name) == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name} asked for, but CUDA is not available on this machine (use --device cpu)")
    device = torch.device(name)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", Dist.from_env().local_rank)
    return device
