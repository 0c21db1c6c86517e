import pytest
import torch

from vertiadaptor.dataset import SyntheticFamily
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.normalization import estimate_stats


@pytest.fixture(scope="session")
def family():
    return SyntheticFamily(seed=0)


@pytest.fixture(scope="session")
def splits(family):
    return family.splits(32, 8)


@pytest.fixture(scope="session")
def stats(splits):
    return estimate_stats(splits[0], torch.Generator().manual_seed(0), num_batches=2)


@pytest.fixture
def small_model(stats):
    torch.manual_seed(3)
    return VA(VAConfig(k=4, hidden=16, embed_hidden=16), stats)


@pytest.fixture(scope="session")
def batch(splits):
    return splits[0].sample(3, 6, 10, torch.Generator().manual_seed(5))
