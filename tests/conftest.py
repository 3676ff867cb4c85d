"""Shared pytest set-up: one torch thread (the CI machine has 2 cores shared by many jobs) and
headless pygame, so rendering tests run without a display or sound card."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _default_dtype_is_restored():
    """Fail loudly if a test leaks a changed torch default dtype into the rest of the suite."""
    before = torch.get_default_dtype()
    yield
    after = torch.get_default_dtype()
    torch.set_default_dtype(before)
    assert after == before, f"test changed torch's default dtype from {before} to {after}"
