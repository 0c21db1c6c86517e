"""k MLPs evaluated at once with stacked weights (docs/design.md section 6).

Weights are stored as ``(k, in, out)`` tensors and applied with one batched
matmul per layer (``torch.baddbmm`` / ``torch.bmm`` / broadcasting
``torch.matmul``): never a Python loop over the k networks. Initialisation matches ``nn.Linear``
(uniform in +-1/sqrt(in) for weights and biases), so a stacked MLP is
statistically the same as k independently initialised ``nn.Sequential``s and
:meth:`StackedMLP.to_sequentials` / :meth:`StackedMLP.from_sequentials`
convert exactly between the two.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    """One stacked layer: x ``(num, B, in)`` or ``(B, in)`` @ w ``(num, in, out)`` + b ``(num, 1|B, out)``, then
    ReLU if ``relu`` -> ``(num, B, out)``.

    With gradients: ``baddbmm`` and an out-of-place ReLU (what autograd needs). Without (planning,
    evaluation, adaptation) the bias is added where it is cheapest, then the ReLU applied in place: in full
    precision after the product, in place on it (skipping ``baddbmm``'s copy of the broadcast bias into its
    output); under a lower-precision autocast (bf16) inside ``baddbmm``, whose one bias copy costs a quarter of
    a broadcast in-place add in bf16 (``benchmarks/adaptation.py``, docs/models.md), so every activation stays
    in bf16 from layer to layer. All compute the same sums; they may differ in rounding only (the product is
    summed before or after the bias)."""
    if torch.is_grad_enabled():
        h = torch.matmul(x, w) + b if x.dim() == 2 else torch.baddbmm(b, x, w)  # (B, in) @ (num, in, out)
        return torch.relu(h) if relu else h
    if x.dim() == 3 and torch.is_autocast_enabled(x.device.type):
        h = torch.baddbmm(b, x, w)
    else:
        h = torch.matmul(x, w) if x.dim() == 2 else torch.bmm(x, w)
        h.add_(b)
    return h.relu_() if relu else h


class StackedMLP(nn.Module):
    """``num`` independent ReLU MLPs with layer sizes ``sizes`` (e.g. [24, h, h, h, h, 6]).

    forward(x): x is ``(num, B, sizes[0])`` (a different input per network) or
    ``(B, sizes[0])`` (one input shared by all networks); returns
    ``(num, B, sizes[-1])``. No activation after the last layer.
    """

    def __init__(self, num: int, sizes: Sequence[int], generator: torch.Generator | None = None):
        super().__init__()
        if num < 1 or len(sizes) < 2:
            raise ValueError(f"StackedMLP needs num >= 1 and >= 2 sizes, got num={num}, sizes={sizes}")
        self.num = int(num)
        self.sizes = [int(s) for s in sizes]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, o in zip(self.sizes[:-1], self.sizes[1:]):
            bound = 1.0 / math.sqrt(i)
            w = torch.empty(num, i, o).uniform_(-bound, bound, generator=generator)
            b = torch.empty(num, 1, o).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    @property
    def num_layers(self) -> int:
        return len(self.weights)

    def first_layer_partial(self, x: torch.Tensor, start: int) -> torch.Tensor:
        """Pre-activation contribution of input columns ``start:`` plus the first bias.

        x: ``(B, in - start)`` shared by all networks -> ``(num, B, h1)``. With
        :meth:`forward`'s ``first_pre`` this lets a caller compute the part of
        the first layer that does not change between RK4 stages only once.
        """
        w = self.weights[0][:, start:, :]
        if torch.is_grad_enabled():
            return torch.matmul(x, w) + self.biases[0]
        return torch.matmul(x, w).add_(self.biases[0])  # in the product's dtype: bf16 under a bf16 autocast

    def forward(self, x: torch.Tensor, first_pre: torch.Tensor | None = None) -> torch.Tensor:
        """x: ``(num, B, in)`` or ``(B, in)``.

        If ``first_pre`` ``(num, B, h1)`` is given, ``x`` holds only the first
        ``x.shape[-1]`` input columns and ``first_pre`` the rest (see
        :meth:`first_layer_partial`).
        """
        n_in = x.shape[-1]
        expect = self.sizes[0] if first_pre is None else None
        if expect is not None and n_in != expect:
            raise ValueError(f"StackedMLP input has {n_in} features, expected {expect}")
        if x.dim() == 3 and x.shape[0] != self.num:
            raise ValueError(f"StackedMLP input leading dim {x.shape[0]} != num networks {self.num}")
        B = x.shape[-2]
        if B > self.inference_tile and not torch.is_grad_enabled():
            # Inference on large batches: evaluate tiles of samples so the (k, tile, h)
            # activations stay in cache (measured ~1.7x at B = 2048 on the 2-core CPU).
            t = self.inference_tile

            def pre(s: int) -> torch.Tensor | None:  # a (num, 1, h) precomputation broadcasts over tiles
                return first_pre if first_pre is None or first_pre.shape[1] == 1 else first_pre[:, s:s + t]

            return torch.cat([self._forward(x[..., s:s + t, :], pre(s)) for s in range(0, B, t)], dim=1)
        return self._forward(x, first_pre)

    inference_tile = 256
    """samples per tile for no-grad evaluation of large batches"""

    def _forward(self, x: torch.Tensor, first_pre: torch.Tensor | None) -> torch.Tensor:
        n_in = x.shape[-1]
        for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
            if layer == 0 and first_pre is not None:
                w, b = w[:, :n_in, :], first_pre
            x = _linear(x, w, b, relu=layer < self.num_layers - 1)
        return x

    def to_sequentials(self) -> list[nn.Sequential]:
        """k separate ``nn.Sequential`` MLPs carrying copies of the same weights."""
        nets = []
        for n in range(self.num):
            layers: list[nn.Module] = []
            for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
                lin = nn.Linear(w.shape[1], w.shape[2])
                with torch.no_grad():
                    lin.weight.copy_(w[n].T)
                    lin.bias.copy_(b[n, 0])
                layers.append(lin)
                if layer < self.num_layers - 1:
                    layers.append(nn.ReLU())
            nets.append(nn.Sequential(*layers).to(w.device, w.dtype))
        return nets

    @classmethod
    def from_sequentials(cls, nets: Sequence[nn.Sequential]) -> "StackedMLP":
        lins = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        sizes = [lins[0][0].in_features] + [lin.out_features for lin in lins[0]]
        out = cls(len(nets), sizes)
        with torch.no_grad():
            for layer in range(len(sizes) - 1):
                out.weights[layer].copy_(torch.stack([ls[layer].weight.T for ls in lins]))
                out.biases[layer].copy_(torch.stack([ls[layer].bias[None] for ls in lins]))
        return out
