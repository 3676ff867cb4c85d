"""Shared pytest set-up: one torch thread (the CI machine has 2 cores shared by many jobs) and
headless pygame, so rendering tests run without a display or sound card."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import torch  # noqa: E402

torch.set_num_threads(1)
