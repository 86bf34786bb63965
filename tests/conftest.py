"""Shared test setup: one torch thread (two threads on a busy 2-core machine run far slower)."""

import torch

torch.set_num_threads(1)
