"""VA's least-squares weighting: sigma units (the default) or pose units, against lstsq on the weighted system."""

import dataclasses
import math

import pytest
import torch

from vertiadaptor.errors import ConfigError
from vertiadaptor.models import VA, VAConfig


def _oracle(model: VA, examples, ridge: float, weight: torch.Tensor) -> torch.Tensor:
    """argmin mean_m ||W (G_m a - y_m)||^2 + ridge ||a||^2 by lstsq on the augmented system (float64)."""
    G = model.basis_increments(examples.pose, examples.control, examples.embedding).double()  # (M, k, 6)
    y = model.conditioning.normalized_targets(examples.pose, examples.next_pose).double()  # (M, 6)
    w = weight.double()
    M, k, _ = G.shape
    A = (G * w).permute(0, 2, 1).reshape(-1, k) / math.sqrt(M)
    b = (y * w).reshape(-1) / math.sqrt(M)
    A = torch.cat([A, math.sqrt(ridge) * torch.eye(k, dtype=A.dtype)])
    b = torch.cat([b, torch.zeros(k, dtype=b.dtype)])
    return torch.linalg.lstsq(A, b[:, None]).solution[:, 0]


@pytest.mark.parametrize("weighting", ["sigma", "pose"])
def test_adaptation_solves_the_weighted_least_squares(stats, batch, weighting):
    torch.manual_seed(3)
    model = VA(VAConfig(k=4, hidden=16, embed_hidden=16, ridge=1e-2, ls_weighting=weighting), stats).eval()
    examples = batch.select(slice(0, 4)).transitions().problem(0)
    weight = model.delta_scale if weighting == "pose" else torch.ones(6)
    expect = _oracle(model, examples, 1e-2, weight)
    got = model.adapt(examples).alpha.double()
    torch.testing.assert_close(got, expect, atol=1e-5, rtol=1e-5)


def test_the_two_weightings_fit_different_coefficients(stats, batch):
    torch.manual_seed(3)
    sigma = VA(VAConfig(k=4, hidden=16, embed_hidden=16), stats).eval()
    pose = VA(dataclasses.replace(sigma.config, ls_weighting="pose"), stats).eval()
    pose.load_state_dict(sigma.state_dict())
    examples = batch.select(slice(0, 4)).transitions().problem(0)
    a_sigma, a_pose = sigma.adapt(examples).alpha, pose.adapt(examples).alpha
    assert (a_sigma - a_pose).abs().max() > 1e-3
    G, y = pose.least_squares_terms(examples.pose, examples.control, examples.embedding, examples.next_pose)
    G0, y0 = sigma.least_squares_terms(examples.pose, examples.control, examples.embedding, examples.next_pose)
    torch.testing.assert_close(G, G0 * sigma.delta_scale)
    torch.testing.assert_close(y, y0 * sigma.delta_scale)


def test_an_unknown_weighting_is_refused():
    with pytest.raises(ConfigError, match="ls_weighting"):
        VAConfig(ls_weighting="raw")
