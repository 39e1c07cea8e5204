"""Which device the learner (and a central inference service) runs on.

``auto`` picks CUDA when ``torch.cuda.is_available()``, else the CPU; actors stay on the CPU. A sampled
batch gets there by :meth:`common.learning.replay.Batch.on`.

Precision: float32 throughout, with TF32 allowed for the CNN's convolutions and matmuls on GPUs that
have it. The LTC's fused ODE step divides by a sum of conductances, and the Q targets are small
differences (rewards are scaled by 0.01), so half precision is not used there.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

_SPEC = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


class DeviceError(ValueError):
    """The requested device does not exist here."""


@dataclass(frozen=True)
class DeviceChoice:
    device: torch.device
    name: str  # e.g. "cpu (2 threads)" or "cuda:0 (NVIDIA H100 80GB HBM3)"

    @property
    def is_cuda(self) -> bool:
        return self.device.type == "cuda"


def select_device(spec: str = "auto", cuda_available: bool | None = None) -> DeviceChoice:
    """Resolve ``auto|cpu|cuda[:N]``; a CUDA request on a machine without one is a DeviceError."""
    if not _SPEC.match(spec):
        raise DeviceError(f"device must be auto, cpu, cuda or cuda:N, got {spec!r}")
    has_cuda = torch.cuda.is_available() if cuda_available is None else cuda_available
    if spec == "auto":
        spec = "cuda" if has_cuda else "cpu"
    if spec == "cpu":
        return DeviceChoice(torch.device("cpu"), f"cpu ({torch.get_num_threads()} threads)")
    if not has_cuda:
        raise DeviceError(f"device {spec!r} requested but CUDA is not available here (use auto or cpu)")
    device = torch.device(spec)
    index = device.index if device.index is not None else 0
    if index >= torch.cuda.device_count():
        raise DeviceError(f"device {spec!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    return DeviceChoice(device, f"{spec} ({torch.cuda.get_device_name(index)})")
