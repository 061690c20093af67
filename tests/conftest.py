import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


@pytest.fixture
def gen():
    """A seeded torch generator; every test that draws random numbers uses it."""
    return torch.Generator().manual_seed(1234)
