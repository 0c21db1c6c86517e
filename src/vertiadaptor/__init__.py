"""VertiAdaptor: terrain-aware kinodynamic modelling and fast online adaptation.

Pipeline stages live in one subpackage each: ``worlds`` (terrain), ``sim``
(MuJoCo vehicle), and the later stages. Shared conventions (frames, units,
class ids) are in ``frames`` and ``worlds.classes``.
"""

__version__ = "0.1.0"
