import numpy as np
import pytest
import torch

from common.learning.device import DeviceError, select_device
from common.learning.replay import stack_sequences
from common.sequences import Sequence


def _batch():
    t = 4
    seq = Sequence(
        obs=np.zeros((t + 1, 85, 85), np.uint8),
        actions=np.zeros(t, np.uint8),
        rewards=np.zeros(t, np.float32),
        terminated=np.zeros(t, bool),
        truncated=np.zeros(t, bool),
        mask=np.ones(t, bool),
        state=np.zeros(23, np.float32),
        first=True,
        policy_version=1,
    )
    return stack_sequences([seq, seq])


def test_auto_is_cpu_without_cuda() -> None:
    choice = select_device("auto", cuda_available=False)
    assert choice.device == torch.device("cpu") and not choice.is_cuda
    assert choice.name.startswith("cpu")


def test_explicit_cpu() -> None:
    assert select_device("cpu", cuda_available=True).device.type == "cpu"


@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_request_without_cuda_names_the_problem(spec: str) -> None:
    with pytest.raises(DeviceError, match="CUDA is not available"):
        select_device(spec, cuda_available=False)


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", "CPU", ""])
def test_malformed_spec(spec: str) -> None:
    with pytest.raises(DeviceError, match="auto, cpu, cuda"):
        select_device(spec)


def test_cpu_path_leaves_the_batch_alone() -> None:
    batch = _batch()
    moved = batch.on(select_device("cpu").device)
    assert moved is batch  # no pinning, no copy on the CPU


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_path_moves_every_tensor() -> None:
    moved = _batch().on(select_device("cuda").device)
    assert all(x.device.type == "cuda" for x in moved)
