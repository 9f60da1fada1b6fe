"""Shared fixtures: the paper preset and its operating point; torch on one thread."""

import os
import tempfile

import pytest

os.environ.setdefault("AFE_CACHE_DIR", tempfile.mkdtemp(prefix="afe-cache-"))


@pytest.fixture(scope="session", autouse=True)
def _one_thread():
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def cfg():
    from ocp.model.params import Config

    return Config()


@pytest.fixture(scope="session")
def eta0(cfg):
    from ocp.model.steady_state import operating_point

    return operating_point(cfg)

