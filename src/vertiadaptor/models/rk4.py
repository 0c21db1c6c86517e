"""Classic fourth-order Runge-Kutta, hand-written (docs/design.md section 6).

The dynamics are integrated over one model step with the control and the
terrain embedding held (zero-order hold), so the vector field is autonomous
over the step: ``f(y)`` instead of ``f(t, y)``.

Note: ``torchdiffeq.odeint(method='rk4')`` uses the 3/8-rule variant of RK4.
Both are 4-stage, 4th-order methods with the same stability polynomial, so they
agree exactly (to rounding) on linear autonomous ODEs and to O(dt^5) per step on
nonlinear ones; the tests use torchdiffeq as an oracle in that sense.
"""

from __future__ import annotations

from typing import Callable

import torch

VectorField = Callable[[torch.Tensor], torch.Tensor]


def rk4_increment(f: VectorField, y0: torch.Tensor, dt: float) -> torch.Tensor:
    """Increment ``y(dt) - y(0)`` of one classic RK4 step of ``dy/dt = f(y)``.

    y0: any shape; ``f`` maps a tensor of that shape to one of the same shape.
    Returns a tensor shaped like ``y0``. Differentiable.
    """
    k1 = f(y0)
    k2 = f(y0 + (0.5 * dt) * k1)
    k3 = f(y0 + (0.5 * dt) * k2)
    k4 = f(y0 + dt * k3)
    return (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_integrate(f: VectorField, y0: torch.Tensor, dt: float, steps: int) -> torch.Tensor:
    """``steps`` RK4 steps from ``y0``; returns ``(steps + 1, *y0.shape)`` states."""
    ys = [y0]
    for _ in range(steps):
        ys.append(ys[-1] + rk4_increment(f, ys[-1], dt))
    return torch.stack(ys)
