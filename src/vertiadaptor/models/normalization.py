"""Input normalisation and output weighting, estimated on the training worlds.

* Inputs: the raw terrain embedding (128) and the control (2) are shifted and
  scaled by their training-set mean and std before the network. Roll and pitch
  (the ODE state) stay in radians, unscaled, so the RK4 state is physical.
* Outputs: the six delta dimensions have different units (m, rad) and scales
  (forward motion per step is ~10x the lateral one). Every comparison of
  deltas or poses is made in units of a per-dimension *target scale* sigma:
  the least-squares inner products use G/sigma and y/sigma, the training loss
  uses (pose error)/sigma, and the basis networks output rates in units of
  sigma/dt (so G/sigma is O(1) at initialisation). sigma is the training-set
  std of the one-step body-frame delta per dimension, except that dx and dy
  share one value (the RMS of their stds) so the planar weighting is rotation
  invariant -- the loss can then be computed on world-frame positions. Each
  sigma is floored at 1e-3 x the largest one (and 1e-6) so a dimension that
  never moves (flat ground: dz = droll = dpitch = 0) does not blow up.

The statistics travel with the model (buffers in the safetensors checkpoint,
plain numbers in its JSON).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from .. import validate
from ..frames import world_to_body_delta
from ..dataset.contract import RAW_EMBED_DIM, TrajectorySampler


_LENGTHS = {"embedding_mean": RAW_EMBED_DIM, "embedding_std": RAW_EMBED_DIM, "control_mean": 2, "control_std": 2,
            "delta_scale": 6}
"""entries of each statistic: the raw embedding (128), the control [steer, speed], the six delta dimensions"""


@dataclasses.dataclass
class NormalizerStats:
    embedding_mean: list[float]
    embedding_std: list[float]
    control_mean: list[float]
    control_std: list[float]
    delta_scale: list[float]
    """sigma: per-dimension scale of ``[dx, dy, dz, droll, dpitch, dyaw]``"""

    @classmethod
    def from_json(cls, values: object, path: Path | None = None) -> "NormalizerStats":
        """The statistics of a model.json's ``stats``: every field a list of finite numbers of its length
        (the stds and scales positive); InputError naming ``path`` and the field otherwise."""
        values = validate.has_keys(validate.mapping(values, "stats", path), list(_LENGTHS), "stats", path)
        return cls(**{name: validate.vector(values[name], f"stats.{name}", path, length=length,
                                            above=None if name.endswith("_mean") else 0)
                      for name, length in _LENGTHS.items()})

    @classmethod
    def identity(cls, embed_dim: int = 128) -> "NormalizerStats":
        return cls([0.0] * embed_dim, [1.0] * embed_dim, [0.0, 0.0], [1.0, 1.0], [1.0] * 6)

    @classmethod
    def from_tensors(cls, control: torch.Tensor, embedding: torch.Tensor, delta: torch.Tensor) -> "NormalizerStats":
        """control ``(M, 2)``, embedding ``(M, E)``, body-frame delta ``(M, 6)``."""
        c = control.double().reshape(-1, control.shape[-1])
        e = embedding.double().reshape(-1, embedding.shape[-1])
        d = delta.double().reshape(-1, 6)
        sd = d.std(0)
        planar = torch.sqrt(0.5 * (sd[0] ** 2 + sd[1] ** 2))
        sd[0] = sd[1] = planar
        sd = torch.clamp(sd, min=max(1e-3 * float(sd.max()), 1e-6))
        floor = lambda s: torch.clamp(s, min=1e-6)  # noqa: E731
        return cls(e.mean(0).tolist(), floor(e.std(0)).tolist(), c.mean(0).tolist(), floor(c.std(0)).tolist(),
                   sd.tolist())


def estimate_stats(sampler: TrajectorySampler, generator: torch.Generator, num_batches: int = 4,
                   num_worlds: int = 8, num_trajectories: int = 10, length: int = 16) -> NormalizerStats:
    """Statistics from ``num_batches`` sampler batches of the *training* worlds."""
    cs, es, ds = [], [], []
    for _ in range(num_batches):
        b = sampler.sample(min(num_worlds, sampler.num_worlds), num_trajectories, length, generator)
        cs.append(b.control.reshape(-1, 2))
        es.append(b.embedding.reshape(-1, b.embedding.shape[-1]))
        ds.append(world_to_body_delta(b.pose[:, :, :-1], b.pose[:, :, 1:]).reshape(-1, 6))
    return NormalizerStats.from_tensors(torch.cat(cs), torch.cat(es), torch.cat(ds))
