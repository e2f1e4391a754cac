"""Shared test settings: deterministic hypothesis profile, float64 by default where precision matters."""

import os

import torch
from hypothesis import settings

settings.register_profile("casf", max_examples=40, deadline=None, derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "casf"))
torch.set_num_threads(1)
