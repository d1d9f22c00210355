"""Process set-up for training: subnormal floats are flushed to zero."""

from __future__ import annotations

import pytest
import torch

from policy.torch_setup import configure_torch


def test_configure_torch_flushes_subnormals_and_sets_threads() -> None:
    threads = torch.get_num_threads()
    try:
        torch.set_flush_denormal(False)  # torch's default (an earlier test in this process may have set it)
        assert torch.tensor([1e-39]).mul(1.0).item() != 0.0  # a subnormal survives
        if not configure_torch(1):
            pytest.skip("this CPU cannot flush subnormals")
        assert torch.get_num_threads() == 1
        assert torch.tensor([1e-39]).mul(1.0).item() == 0.0
        assert torch.tensor([1e-30]).mul(1.0).item() == pytest.approx(1e-30)  # normal floats untouched
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(threads)
