"""Test-session settings shared by every tier."""

from __future__ import annotations

import torch

# The suite runs on 2-core machines beside other work: with more than one
# intra-op thread a loaded machine stalls small policy forwards for hundreds
# of milliseconds (measured ~0.5 s against ~1 ms), which trips the emulated
# drives' watchdogs. The daemon itself runs torch on one thread too.
torch.set_num_threads(1)
