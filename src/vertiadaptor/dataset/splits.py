"""World-level splits of a dataset (docs/design.md section 5: by world, never by sample).

A store holds three splits, ``train``, ``val`` and ``test``, as lists of world
hashes (``DatasetStore.splits``; every world is ``train`` until split).
:func:`draw_splits` draws them (``vertiadaptor dataset split``): named worlds,
else seeded random fractions, the rest train; :func:`class_coverage` reports
the surface classes that a val or test world has and no training world.

:func:`held_out_worlds` is the one rule for the worlds held out from training
when a stage needs some (validation, tuning, the embedding probe, the
evaluation): the first non-empty split it prefers; with none, either one
training world held out (the stages that can validate on it: the SWAE
training and the probe) or an error that says to run ``dataset split`` (the
kinodynamic training, the evaluation and the tuning, whose held-out worlds
must be the dataset's own).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from ..errors import InputError
from ..worlds.classes import CLASS_NAMES
from .store import DatasetStore

TRAIN, VALIDATION, TEST = "train", "val", "test"
SPLITS = (TRAIN, VALIDATION, TEST)


class HeldOut(NamedTuple):
    """Training worlds, the worlds held out from them and where those come from (``source``)."""

    train: list[str]
    held: list[str]
    source: str

    @property
    def unseen(self) -> bool:
        """Whether no held-out world is a training world (False only for a dataset of one world)."""
        return not set(self.held) & set(self.train)


def held_out_worlds(store: DatasetStore, prefer: Sequence[str] = (VALIDATION,), seed: int | None = None,
                    avoid: Sequence[str] = ()) -> HeldOut:
    """The train split and the first non-empty split of ``prefer`` (``source``: "NAME split").

    With none of them: for ``seed`` None, an InputError that says to run ``vertiadaptor dataset split``;
    else one train world drawn with ``seed`` (among those not in ``avoid`` when there are any) is held out
    ("one train world held out"), and a dataset of one train world holds that world itself (not
    :attr:`HeldOut.unseen`). An empty train split is an InputError.
    """
    splits = store.splits()
    train = sorted(splits.get(TRAIN, []))
    if not train:
        raise InputError("the dataset's train split has no worlds", store.path)
    for name in prefer:
        if splits.get(name):
            return HeldOut(train, sorted(splits[name]), f"{name} split")
    wanted = " or ".join(prefer)
    if seed is None:
        raise InputError(f"the dataset has no {wanted} worlds; run `vertiadaptor dataset split` first", store.path)
    if len(train) == 1:
        return HeldOut(train, train, f"the dataset's only train world (no {wanted} split; nothing held out)")
    candidates = [w for w in train if w not in set(avoid)] or train
    held = candidates[int(np.random.default_rng(seed).integers(len(candidates)))]
    return HeldOut([w for w in train if w != held], [held], "one train world held out")


def resolve_worlds(store: DatasetStore, names: Sequence[str]) -> list[str]:
    """The world hashes of world names or hashes; InputError naming an unknown one."""
    by_name = {store.world_meta(k)["name"]: k for k in store.world_hashes()}
    out = []
    for item in names:
        key = by_name.get(item, item if item in store.world_hashes() else None)
        if key is None:
            raise InputError(f"unknown world {item!r}; known: {', '.join(sorted(by_name))}", store.path)
        out.append(key)
    return out


def draw_splits(keys: list[str], test: list[str] | None, val: list[str] | None, test_fraction: float,
                val_fraction: float, seed: int) -> dict[str, list[str]]:
    """Train / val / test world lists: ``test`` and ``val`` as given, else ``round(fraction * len(keys))``
    worlds of a random order drawn with ``seed`` (test first); the rest train (possibly none)."""
    test, val = list(test or []), list(val or [])
    rest = [k for k in np.random.default_rng(seed).permutation(keys).tolist() if k not in test and k not in val]
    if not test:
        n = int(round(test_fraction * len(keys)))
        test, rest = rest[:n], rest[n:]
    if not val:
        n = int(round(val_fraction * len(keys)))
        val, rest = rest[:n], rest[n:]
    return {TRAIN: sorted(rest), VALIDATION: sorted(val), TEST: sorted(test)}


def class_coverage(store: DatasetStore, splits: dict[str, list[str]]) -> dict:
    """The surface classes of the training worlds (``train_classes``) and, per class that a val or test
    world has but no training world, the names of those worlds (``val_classes_not_in_train``,
    ``test_classes_not_in_train``)."""
    classes = {k: store.world_classes(k) for keys in splits.values() for k in keys}
    train = set().union(*(classes[k] for k in splits[TRAIN]))
    out: dict = {"train_classes": [CLASS_NAMES[c] for c in sorted(train)]}
    for split in (VALIDATION, TEST):
        missing = sorted(set().union(*(classes[k] for k in splits[split])) - train)
        out[f"{split}_classes_not_in_train"] = {
            CLASS_NAMES[c]: ",".join(store.world_meta(k)["name"] for k in splits[split] if c in classes[k])
            for c in missing}
    return out
