"""Contact parameters per terrain class and hardness (docs/design.md section 4).

MuJoCo has no soil model. Rigid classes are plain frictional contacts with the
patch's sliding friction. Deformable classes (mud, sand, snow) are emulated
with four knobs that act on the wheel geom the simulator writes every control
step:

- sinkage: the wheel's collision radius shrinks by ``sink_m`` (the chassis
  rides lower and the effective rolling radius drops, so the same wheel speed
  moves the car less: slip);
- rolling resistance: ``condim = 6`` with rolling friction ``rolling_m``;
- soil resistance, a horizontal force against each wheel's motion over the
  patch: a viscous bulldozing drag ``drag_nspm`` (N per m/s) plus a
  compaction resistance proportional to the wheel's normal load and to its
  sinkage, which grows with the wheel's slip (``soil_resistance``,
  ``slip_sinkage``; the simulator's ``_soil_forces``). Calibrated on flat
  soft sand: a 1.5 m/s command gives 0.74 m/s (the radius-and-drag model
  before it gave 0.76), 3 m/s gives 1.28 m/s (1.21);
- a softer contact (longer ``solref`` time constant, lower ``solimp``).

The table is indexed by ``[class_id, hardness + 1]`` (hardness -1 = rigid,
0 hard, 1 medium, 2 soft), so a whole world is turned into per-patch arrays
once with :func:`patch_surfaces` and the per-step lookup is a gather.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..worlds.classes import CLASSES, NUM_CLASSES


@dataclass(frozen=True)
class SurfaceConfig:
    """Contact parameters; defaults are the prototype's values (docs/design.md section 4).

    Tuples indexed by hardness (hard, medium, soft) apply to every deformable
    class; the class itself only changes the sliding friction (the patch's).
    """

    rigid_torsional: float = 0.005
    """torsional friction (m) of rigid contacts (condim 3 ignores it)"""
    rigid_solref: tuple[float, float] = (0.02, 1.0)
    rigid_solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    sink_m: tuple[float, float, float] = (0.005, 0.012, 0.020)
    """wheel radius reduction on deformable patches (hard, medium, soft)"""
    rolling_m: tuple[float, float, float] = (0.003, 0.006, 0.012)
    """rolling friction (m) with condim 6 on deformable patches"""
    drag_nspm: tuple[float, float, float] = (0.25, 0.5, 1.0)
    """viscous bulldozing drag per wheel, N per m/s"""
    soil_resistance: float = 0.25
    """compaction resistance per unit of normal load and of relative sinkage (sinkage / wheel radius) on
    deformable patches; the resistance grows with slip through ``slip_sinkage``"""
    slip_sinkage: float = 1.0
    """extra sinkage per unit of |longitudinal slip| in the compaction resistance (a spinning wheel digs in)"""
    deform_torsional: float = 0.01
    deform_solref: tuple[tuple[float, float], ...] = ((0.025, 1.0), (0.03, 1.0), (0.04, 1.0))
    deform_solimp: tuple[tuple[float, ...], ...] = (
        (0.85, 0.93, 0.002, 0.5, 2.0), (0.8, 0.9, 0.004, 0.5, 2.0), (0.75, 0.9, 0.006, 0.5, 2.0))


@dataclass
class SurfaceTable:
    """Per-(class, hardness) parameters except the sliding friction, which is per patch.

    All arrays are indexed ``[class_id, hardness + 1]`` -> (10, 4, ...).
    """

    torsional: np.ndarray  # (10, 4)
    rolling_m: np.ndarray  # (10, 4)
    solref: np.ndarray  # (10, 4, 2)
    solimp: np.ndarray  # (10, 4, 5)
    condim: np.ndarray  # (10, 4) int
    sink_m: np.ndarray  # (10, 4)
    drag_nspm: np.ndarray  # (10, 4)

    @classmethod
    def from_config(cls, cfg: SurfaceConfig) -> "SurfaceTable":
        shape = (NUM_CLASSES, 4)
        t = cls(torsional=np.full(shape, cfg.rigid_torsional), rolling_m=np.zeros(shape),
                solref=np.broadcast_to(np.asarray(cfg.rigid_solref, float), shape + (2,)).copy(),
                solimp=np.broadcast_to(np.asarray(cfg.rigid_solimp, float), shape + (5,)).copy(),
                condim=np.full(shape, 3, np.int32), sink_m=np.zeros(shape), drag_nspm=np.zeros(shape))
        for c in CLASSES:
            if not c.deformable:
                continue
            for h in range(3):  # Hardness.HARD .. SOFT -> column h + 1
                k = (c.id, h + 1)
                t.torsional[k] = cfg.deform_torsional
                t.rolling_m[k] = cfg.rolling_m[h]
                t.solref[k] = cfg.deform_solref[h]
                t.solimp[k] = cfg.deform_solimp[h]
                t.condim[k] = 6
                t.sink_m[k] = cfg.sink_m[h]
                t.drag_nspm[k] = cfg.drag_nspm[h]
        return t


@dataclass
class PatchSurfaces:
    """A world's surface parameters on its patch grid, ready to gather.

    Shapes: ``friction`` (P, P, 3) [sliding, torsional, rolling], ``solref``
    (P, P, 2), ``solimp`` (P, P, 5), ``condim`` (P, P), ``sink_m`` (P, P),
    ``drag_nspm`` (P, P), ``class_id`` (P, P), ``hardness`` (P, P).
    """

    friction: np.ndarray
    solref: np.ndarray
    solimp: np.ndarray
    condim: np.ndarray
    sink_m: np.ndarray
    drag_nspm: np.ndarray
    class_id: np.ndarray
    hardness: np.ndarray
    half_m: float
    patch_m: float
    extra: dict = field(default_factory=dict)

    @property
    def num_patches(self) -> int:
        return self.class_id.shape[0]

    def patch_flat_index(self, xy: np.ndarray) -> np.ndarray:
        """Flat patch index (row * P + col) of points ``xy`` (K, 2), same rule as World.patch_index."""
        p = self.num_patches
        k = np.floor((xy + self.half_m) * (1.0 / self.patch_m)).astype(np.int64)
        np.clip(k, 0, p - 1, out=k)
        return k[:, 1] * p + k[:, 0]


def patch_surfaces(world, cfg: SurfaceConfig | None = None) -> PatchSurfaces:
    """Per-patch contact parameters of ``world`` (a vertiadaptor World), its hidden multipliers
    (``world.hidden``, a ``worlds.hidden.HiddenTerrain``) applied: sliding friction x ``friction`` on every
    patch, ``sink_m`` x ``sinkage``, ``drag_nspm`` x ``drag`` and rolling friction (m) x ``rolling`` (the last
    three are zero on rigid patches)."""
    table = SurfaceTable.from_config(cfg or SurfaceConfig())
    hidden = world.hidden
    cls = world.patch_class.astype(np.int64)
    hard = world.patch_hardness.astype(np.int64) + 1
    fr = np.stack([world.patch_friction.astype(np.float64) * hidden.friction, table.torsional[cls, hard],
                   table.rolling_m[cls, hard] * hidden.rolling], -1)
    return PatchSurfaces(
        friction=fr, solref=table.solref[cls, hard], solimp=table.solimp[cls, hard],
        condim=table.condim[cls, hard], sink_m=table.sink_m[cls, hard] * hidden.sinkage,
        drag_nspm=table.drag_nspm[cls, hard] * hidden.drag, class_id=cls, hardness=hard - 1,
        half_m=float(world.half_m), patch_m=float(world.patch_m))
