"""The dataset store: one Zarr v3 directory a dataset.

Layout::

    DATASET.zarr/
      zarr.json                  attrs: schema, dt_s, collection config, splits
      worlds/<hash>/             the worlds driven, by content hash (self-contained store)
        heights (n, n) f4, patch_class (P, P) u1, patch_friction (P, P) f4,
        patch_hardness (P, P) i1, start_goal (G, 2, 3) f4; attrs: ``World.meta()`` (hidden multipliers
        included); a world whose content hash is not its folder name is reported as altered
      episodes/<episode id>/     one group an episode, written completely or not at all
        time_s (T+1,) f8, pose (T+1, 6) f8 world [x y z roll pitch yaw],
        control (T, 2) f4 [steer, speed], speed_cmd_mps (T,) f4, speed_mps (T+1,) f4
        (every value finite and plausible, :func:`check_episode_arrays`)
        attrs: world (hash), world_name, level, kind, outcome, seed, start, policy
      embeddings/<key>/<episode id>  (T+1, 128) f4 terrain codes (the embed stage); attrs of <key>: what
                                 the key stands for, with the SWAE checkpoints' paths (relative to the store
                                 unless absolute: ``files.recorded_path``)
      writer.lock                the pid of the process writing the store (an flock held while it writes)
      .staging/<pid>/            what that writer is writing

Rules (docs/data.md):

- Readers never modify the store. One writer at a time: every write takes
  the ``writer.lock`` flock (a second writer gets an error naming the
  holder's pid; the kernel drops the lock of a killed process, so a stale
  lock file is simply taken over).
- A group is written into the writer's own ``.staging/<pid>/``, its
  attributes last (an episode's ``arrays`` attribute, its shapes, is the
  completeness mark), then renamed into place (an atomic directory rename
  on a local filesystem). Only complete episodes are listed; incomplete or
  inconsistent folders are reported on open and replaced by the next
  ``collect``.
- Every chunk carries a crc32c checksum; reading a missing, truncated or
  altered chunk is an error naming the episode (or world) and the array.
- Names that become folders (episode ids, embedding keys) are checked with
  ``files.check_name``; world names are unique in a store.
- An episode's arrays are checked by :func:`check_episode_arrays` when it is
  written (whoever wrote it: ``collect``, ``import-rosbag``) and when it is
  read, so ``verify`` and every reader agree on what a sound episode is.

Nothing time-dependent is stored: the same collection config gives
byte-identical episode files.

These rules are one contract, kept by one class, :class:`DatasetStore`:
this module holds its lock and staging, worlds, episodes and splits; its
embedding cache (``embedding_cache.py``) and its ``verify`` / ``repair``
(``integrity.py``) are parts of it in modules of their own, on the same
layout, lock and staging; ``zarr_files.py`` keeps their arrays (checksummed
chunks, read whole).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import secrets
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import zarr

from .. import validate
from ..control import DT_S
from ..errors import InputError
from ..files import check_name
from ..resume import differences
from ..worlds.classes import CLASS_NAMES, NUM_CLASSES
from ..worlds.hidden import HiddenTerrain
from ..worlds.world import World
from .embedding_cache import EmbeddingCache
from .integrity import Integrity
from .zarr_files import create_array, open_arrays, read_metadata, read_whole

SCHEMA = "vertiadaptor.dataset/1"
EPISODE_ARRAYS = ("time_s", "pose", "control", "speed_cmd_mps", "speed_mps")
_WORLD_ARRAYS = ("heights", "patch_class", "patch_friction", "patch_hardness", "start_goal")
LOCK_FILE = "writer.lock"
LOCK_POLL_S = 0.02
"""how often a writer that waits for the lock tries it again"""
STAGING = ".staging"
MAX_POSITION_M = 1e4
"""the largest |x|, |y|, |z| (m) of a logged pose: beyond every world (at most 4097 cells of at most 1 m a side,
heights within 1000 m)"""
MAX_ANGLE_RAD = 2 * math.pi
"""the largest |roll|, |pitch|, |yaw| (rad) of a logged pose: wrapped angles plus pose-estimate noise"""
MAX_SPEED_MPS = 50.0
"""the largest |speed| (m/s), commanded or measured: ten times what the simulated robot reaches, far above any
ground robot the models describe"""
_PLAUSIBLE = (("pose", np.s_[:, 0:3], MAX_POSITION_M, "position", "m"),
              ("pose", np.s_[:, 3:6], MAX_ANGLE_RAD, "roll / pitch / yaw", "rad"),
              ("control", np.s_[:, 0], 1.0, "steering command", ""),
              ("control", np.s_[:, 1], MAX_SPEED_MPS, "speed command", "m/s"),
              ("speed_cmd_mps", np.s_[:], MAX_SPEED_MPS, "speed command", "m/s"),
              ("speed_mps", np.s_[:], MAX_SPEED_MPS, "measured speed", "m/s"))
"""(array, columns, largest magnitude, what, unit) of the values :func:`check_episode_arrays` bounds"""


def check_episode_arrays(episode_id: str, arrays: dict[str, np.ndarray], path: str | Path) -> None:
    """InputError naming ``path`` (the store, or the source of the episode) and the episode unless ``arrays``
    (:data:`EPISODE_ARRAYS`) are an episode: numeric, shaped time_s (T+1,), pose (T+1, 6), control (T, 2),
    speed_cmd_mps (T,), speed_mps (T+1,), and every value finite and plausible (times increasing, positions
    within :data:`MAX_POSITION_M`, angles within :data:`MAX_ANGLE_RAD`, steering in [-1, 1], speeds within
    :data:`MAX_SPEED_MPS`). The one check of data entering or read from a store."""
    what = f"episode {episode_id}"
    for name in EPISODE_ARRAYS:
        if not (isinstance(arrays[name], np.ndarray) and np.issubdtype(arrays[name].dtype, np.number)):
            raise InputError(f"{what}: {name} must be a numeric array", path)
    steps = len(arrays["control"]) if arrays["control"].ndim == 2 else -1
    shapes = {"time_s": (steps + 1,), "pose": (steps + 1, 6), "control": (steps, 2), "speed_cmd_mps": (steps,),
              "speed_mps": (steps + 1,)}
    for name, shape in shapes.items():
        if arrays[name].shape != shape:
            raise InputError(f"{what}: {name} has shape {arrays[name].shape}; an episode of T transitions has "
                             "time_s (T+1,), pose (T+1, 6), control (T, 2), speed_cmd_mps (T,), speed_mps (T+1,)", path)
    time_s = arrays["time_s"]
    if not (np.isfinite(time_s).all() and (np.diff(time_s) > 0).all()):
        raise InputError(f"{what}: time_s must be finite and increasing", path)
    for name, columns, limit, label, unit in _PLAUSIBLE:
        values = arrays[name][columns]
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(values) <= limit)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InputError(f"{what}: {name}[{index[0]}] has {label} {float(values[index]):g}; it must be finite "
                             f"with magnitude at most {limit:g}{' ' + unit if unit else ''}", path)


def _episode_problem(folder: Path) -> str | None:
    """Why the episode folder is not a complete episode (metadata only), or None."""
    meta = read_metadata(folder)
    if meta is None:
        return "no readable zarr.json"
    attrs = meta.get("attributes") or {}
    shapes = attrs.get("arrays")  # None: written before the mark (its metadata checked, not its shapes)
    if not isinstance(shapes, (dict, type(None))) or "outcome" not in attrs or "world" not in attrs:
        return "metadata incomplete (no arrays / outcome / world attribute)"
    for name in EPISODE_ARRAYS:
        array_meta = read_metadata(folder / name)
        if array_meta is None:
            return f"array {name} has no readable zarr.json"
        if shapes is not None and array_meta.get("shape") != shapes.get(name):
            return f"array {name} has shape {array_meta.get('shape')}, the episode says {shapes.get(name)}"
    return None


def _checked_attrs(folder: Path, attrs: dict, worlds: list[str]) -> dict:
    """The attributes of the complete episode at ``folder``, their values checked (``world`` one of the stored
    ``worlds``, ``outcome``, ``steps`` = its transitions, ``start``); InputError naming its zarr.json and the
    field otherwise."""
    path = folder / "zarr.json"
    if validate.text(attrs["world"], "world", path) not in worlds:
        raise InputError(f"episode {folder.name}: its world {attrs['world']} is not in the store (run `vertiadaptor "
                         "dataset verify --repair`)", path)
    validate.text(attrs["outcome"], "outcome", path)
    if "steps" in attrs:
        shapes = attrs.get("arrays")
        steps = validate.integer(attrs["steps"], "steps", path, at_least=0)
        if shapes is not None and steps != shapes["control"][0]:
            raise InputError(f"steps is {steps}, but the episode holds {shapes['control'][0]} transitions", path)
    if "start" in attrs:
        validate.vector(attrs["start"], "start", path, length=3)
    return attrs


LEGACY_POLICY = "sinusoid"
"""the policy of what was collected before policies were recorded, when the sinusoid was the only exploration:
an episode whose recorded policy has no ``type``, a store whose collect plan names none (and the first policy
of a store that records no plan)"""


def episode_policy(attrs: dict) -> str:
    """The name of the exploration policy that drove an episode (its attributes ``attrs``: ``policy.type``;
    :data:`LEGACY_POLICY` for a policy recorded without one); "" for one that records none (an imported log)."""
    policy = attrs.get("policy")
    return policy.get("type", LEGACY_POLICY) if isinstance(policy, dict) and policy else ""


NO_POLICY = "none"
"""the policy name ``info`` gives a drive that records no exploration policy (an imported log)"""


@dataclass
class Episode:
    """One logged episode at 10 Hz. Shapes: time_s (T+1,), pose (T+1, 6),
    control (T, 2), speed_cmd_mps (T,), speed_mps (T+1,)."""

    id: str
    world: str  # world content hash
    time_s: np.ndarray
    pose: np.ndarray
    control: np.ndarray
    speed_cmd_mps: np.ndarray
    speed_mps: np.ndarray
    attrs: dict

    @property
    def num_transitions(self) -> int:
        return len(self.control)

    @property
    def outcome(self) -> str:
        return self.attrs["outcome"]


class DatasetStore(EmbeddingCache, Integrity):
    """Read/append access to a dataset directory (see the module docstring); the embedding cache's methods come
    from :class:`EmbeddingCache`, ``verify`` and ``repair`` from :class:`Integrity`."""

    def __init__(self, path: str | Path, create: bool = False, attrs: dict | None = None):
        """Open the store at ``path`` (``create``: make it with root ``attrs`` if missing). Opening writes
        nothing; it reports incomplete episode folders on stderr (``incomplete_episodes``)."""
        self.path = Path(path)
        if create and not (self.path / "zarr.json").exists():
            self._create(attrs or {})
        elif not (self.path / "zarr.json").exists():
            raise InputError("not a dataset (no zarr.json); create one with `vertiadaptor collect`"
                             if not self.path.is_file() else "is a file, not a dataset store directory", self.path)
        try:
            self.root = zarr.open_group(self.path, mode="a")
        except Exception as e:  # zarr raises several types on corrupt metadata
            raise InputError(f"cannot open the dataset store: {e}", self.path) from None
        schema = self.root.attrs.get("schema")
        if schema != SCHEMA:
            raise InputError(f"unsupported dataset schema {schema!r} (expected {SCHEMA})", self.path)
        dt_s = validate.number(self.root.attrs.get("dt_s"), "dt_s", self.path / "zarr.json", above=0)
        if dt_s != DT_S:
            raise InputError(f"dt_s must be {DT_S:g} s (the step every stage assumes), got {dt_s:g}",
                             self.path / "zarr.json")
        self._world_cache: dict[str, World] = {}
        self._lock_fd: int | None = None
        self._lock_depth = 0
        incomplete = self.incomplete_episodes()
        if incomplete:
            print(f"warning: {self.path}: {len(incomplete)} incomplete episode folder(s) ({', '.join(incomplete)}); "
                  "the next `vertiadaptor collect` replaces them", file=sys.stderr)

    def _create(self, attrs: dict) -> None:
        """Write the empty store into a folder of its own beside ``path`` and rename it into place, so a
        store killed while being created is either absent or whole. Of creators racing for one path exactly
        one rename wins (a rename replaces nothing but an empty directory); the others delete their folder
        and open the winner's store, whole once visible."""
        if self.path.is_file():
            raise InputError("is a file, not a dataset store directory", self.path)
        tmp = self.path.with_name(f".{self.path.name[:64]}.creating-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            self._write_empty(tmp, attrs)
            os.replace(tmp, self.path)  # onto nothing or an empty directory the user made
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):  # else the path is taken
                raise InputError(f"cannot create the dataset store ({e.strerror or e})", self.path) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if not (self.path / "zarr.json").exists():
            raise InputError("exists and is not a dataset store (no zarr.json); choose another path", self.path)

    @staticmethod
    def _write_empty(folder: Path, attrs: dict) -> None:
        """An empty store (root attributes ``attrs``, no worlds, no episodes) at the new ``folder``."""
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
            root = zarr.open_group(folder, mode="w-", attributes={"schema": SCHEMA, "dt_s": DT_S, **attrs})
            root.require_group("worlds")
            root.require_group("episodes")
        except OSError as e:
            raise InputError(f"cannot create the dataset store ({e.strerror or e})", folder.parent) from None

    # ---- the writer lock ------------------------------------------------
    @contextlib.contextmanager
    def writing(self, wait_s: float = 0.0) -> Iterator["DatasetStore"]:
        """Hold the store's writer lock (re-entrant) while the block runs; InputError naming the holder's
        pid if another process writes and has not let go of the lock within ``wait_s`` seconds (for writers
        that hold it a moment at a time, such as ``embed encode``). On taking the lock, staging left by dead
        writers is removed."""
        if self._lock_depth == 0:
            self._acquire(wait_s)
        self._lock_depth += 1
        try:
            yield self
        finally:
            self._lock_depth -= 1
            if self._lock_depth == 0:
                shutil.rmtree(self._staging(), ignore_errors=True)
                os.close(self._lock_fd)
                self._lock_fd = None

    def _acquire(self, wait_s: float) -> None:
        lock = self.path / LOCK_FILE
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() < deadline:
                    time.sleep(LOCK_POLL_S)
                    continue
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise InputError(f"another process (pid {holder}) is writing this store ({LOCK_FILE}); wait "
                                 "until it ends: one writer at a time", self.path) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        shutil.rmtree(self.path / STAGING, ignore_errors=True)  # no other writer is alive: its staging is dead

    def _staging(self) -> Path:
        return self.path / STAGING / str(os.getpid())

    def _stage(self, name: str) -> Path:
        """An empty staging folder of this writer for ``name``."""
        folder = self._staging() / name
        shutil.rmtree(folder, ignore_errors=True)
        folder.parent.mkdir(parents=True, exist_ok=True)
        return folder

    # ---- attributes -----------------------------------------------------
    @property
    def attrs(self) -> dict:
        """The root attributes as on disk now (another process may have written them since opening)."""
        return dict((read_metadata(self.path) or {}).get("attributes", {}))

    def update_attrs(self, **values) -> None:
        with self.writing():
            self.root = zarr.open_group(self.path, mode="a")  # the attributes as on disk, not as opened
            self.root.attrs.update(values)

    # ---- worlds ---------------------------------------------------------
    def world_hashes(self) -> list[str]:
        """The content hashes of the stored worlds (their folders; a damaged one fails when read)."""
        directory = self.path / "worlds"
        return sorted(p.name for p in directory.iterdir() if p.is_dir()) if directory.is_dir() else []

    def check_world(self, world: World) -> str:
        """The content hash of ``world``; InputError if the store holds a different world of its name (names
        identify worlds in splits and reports), so a writer can check every world before writing any."""
        key = world.content_hash()
        known = self.world_hashes()
        if key in known:
            return key
        check_name(world.name, "world name")
        same_name = [k for k in known if self.world_meta(k)["name"] == world.name]
        if same_name:
            raise InputError(f"the store already holds a different world named {world.name!r} (hash {same_name[0]}, "
                             f"this one {key}; regenerated?): give it another name or collect into a new out folder",
                             self.path, field="out")
        return key

    def add_world(self, world: World) -> str:
        """Store ``world`` under its content hash (no-op if present); returns the hash. A different world
        with the same name is refused (:meth:`check_world`)."""
        key = self.check_world(world)
        if key in self.world_hashes():
            return key
        meta = world.meta()
        with self.writing():
            staging = self._stage(f"world-{key}")
            g = zarr.open_group(staging, mode="w")
            for name in _WORLD_ARRAYS:
                create_array(g, name, getattr(world, name), (512, 512) if name == "heights" else None)
            g.attrs.update(meta)
            self.root.require_group("worlds")
            os.replace(staging, self.path / "worlds" / key)
        return key

    def world(self, key: str) -> World:
        """The stored world ``key``, hidden multipliers included (stores written before them: all ones);
        InputError naming its folder if an array is damaged, its attributes are invalid or its content hash is
        not ``key`` (an altered world)."""
        if key not in self._world_cache:
            m = self.world_meta(key)
            folder = self.path / "worlds" / key
            what = f"world {m['name']} ({key})"
            arrays = {n: read_whole(a, f"{what} array {n}", folder / n)
                      for n, a in open_arrays(folder, _WORLD_ARRAYS, what).items()}
            validate.has_keys(m, ("level", "seed", "kind", "cell_m", "patch_m", "source", "metadata"), what,
                              folder / "zarr.json")
            with validate.naming(folder / "zarr.json", what):
                hidden = HiddenTerrain.from_dict(m["hidden"]) if "hidden" in m else HiddenTerrain()
                world = World(**arrays, level=m["level"], seed=m["seed"], name=m["name"], kind=m["kind"],
                              cell_m=m["cell_m"], patch_m=m["patch_m"], source=m["source"],
                              metadata=m["metadata"], hidden=hidden)
            if world.content_hash() != key:
                raise InputError(f"{what}: its content hash is {world.content_hash()}, not its folder name: the "
                                 "world was altered (run `vertiadaptor dataset verify --repair`, then `collect` "
                                 "again)", folder)
            self._world_cache[key] = world
        return self._world_cache[key]

    def world_meta(self, key: str) -> dict:
        """The attributes of world ``key`` (name, level, ...); InputError if absent or damaged."""
        if key not in self.world_hashes():
            raise InputError(f"world {key} not in the store", self.path)
        folder = self.path / "worlds" / key
        meta = read_metadata(folder)
        if meta is None or "name" not in (meta.get("attributes") or {}):
            raise InputError(f"world {key}: metadata missing or unreadable", folder / "zarr.json")
        return dict(meta["attributes"])

    # ---- episodes -------------------------------------------------------
    def _episode_folders(self) -> list[Path]:
        directory = self.path / "episodes"
        return sorted(p for p in directory.iterdir() if p.is_dir()) if directory.is_dir() else []

    def episode_ids(self) -> list[str]:
        """The complete episodes (metadata checked; chunks are checked when read)."""
        return [p.name for p in self._episode_folders() if _episode_problem(p) is None]

    def incomplete_episodes(self) -> dict[str, str]:
        """Episode folder -> what is wrong with it, for folders that are not complete episodes."""
        problems = {p.name: _episode_problem(p) for p in self._episode_folders()}
        return {name: why for name, why in problems.items() if why is not None}

    def remove_episode(self, episode_id: str) -> None:
        """Drop an episode and its cached embeddings, so the next ``collect`` writes it again."""
        check_name(episode_id, "episode id", self.path)
        with self.writing():
            for folder in [self.path / "episodes" / episode_id,
                           *(self.path / "embeddings" / k / episode_id for k in self.embedding_keys())]:
                if folder.exists():
                    trash = self._stage(f"removed-{folder.parent.name}-{episode_id}")
                    os.replace(folder, trash)  # out of sight at once, deleted with the staging

    def write_episode(self, episode: Episode) -> None:
        """Write ``episode`` atomically; a complete episode of that id is left as is, an incomplete
        folder of that id is replaced."""
        check_name(episode.id, "episode id", self.path)
        check_episode_arrays(episode.id, {name: getattr(episode, name) for name in EPISODE_ARRAYS}, self.path)
        final = self.path / "episodes" / episode.id
        with self.writing():
            if final.exists():
                if _episode_problem(final) is None:
                    return
                self.remove_episode(episode.id)
            staging = self._stage(episode.id)
            g = zarr.open_group(staging, mode="w")
            for name in EPISODE_ARRAYS:
                create_array(g, name, getattr(episode, name))
            shapes = {name: list(getattr(episode, name).shape) for name in EPISODE_ARRAYS}
            g.attrs.update({"world": episode.world, **episode.attrs, "arrays": shapes})  # last: the mark
            self.root.require_group("episodes")
            os.replace(staging, final)

    def write_missing(self, drives: list[tuple[World, list[Episode]]], same: tuple[str, ...], other: str,
                      field: str | tuple[str, ...] = "out") -> tuple[list[str], list[str]]:
        """Write the worlds and the episodes of ``drives`` the store lacks, holding its writer lock; returns
        ``(new ids, skipped ids)``. InputError, before anything is written, if a stored episode of the same id
        differs in an attribute of ``same`` (it came from ``other``, e.g. "another bag", or with other settings)
        or the store holds another world of a new episode's world name."""
        with self.writing():
            have = self.episode_attrs()
            for world, episodes in drives:
                if any(e.id not in have for e in episodes):
                    self.check_world(world)
                for episode in episodes:
                    if episode.id in have:
                        differ = differences({k: have[episode.id].get(k) for k in same},
                                             {k: episode.attrs.get(k) for k in same})
                        if differ:
                            raise InputError(f"episode {episode.id} came from {other} or with other settings "
                                             f"({differ}); give the same values or another store", self.path,
                                             field=field)
            new = [(world, e) for world, episodes in drives for e in episodes if e.id not in have]
            for world, episode in new:
                self.add_world(world)
                self.write_episode(episode)
        return [e.id for _, e in new], [e.id for _, episodes in drives for e in episodes if e.id in have]

    def episode(self, episode_id: str) -> Episode:
        check_name(episode_id, "episode id", self.path)
        folder = self.path / "episodes" / episode_id
        if not folder.is_dir():
            raise InputError(f"episode {episode_id} not in the store", self.path)
        problem = _episode_problem(folder)
        if problem is not None:
            raise InputError(f"episode {episode_id} is incomplete ({problem}); the next `vertiadaptor collect` "
                             "replaces it", folder)
        what = f"episode {episode_id}"
        arrays = {n: read_whole(a, f"{what} array {n}", folder / n)
                  for n, a in open_arrays(folder, EPISODE_ARRAYS, what).items()}
        check_episode_arrays(episode_id, arrays, folder)
        attrs = _checked_attrs(folder, read_metadata(folder)["attributes"], self.world_hashes())
        return Episode(id=episode_id, world=attrs["world"], attrs=attrs, **arrays)

    def episode_attrs(self) -> dict[str, dict]:
        """Episode id -> attributes of the complete episodes, read from each episode's metadata only; InputError
        for an episode whose attributes are invalid or whose world is not in the store (as :meth:`episode`,
        so every reader refuses it, none leaves it out)."""
        out, worlds = {}, self.world_hashes()
        for folder in self._episode_folders():
            if _episode_problem(folder) is None:
                out[folder.name] = _checked_attrs(folder, read_metadata(folder)["attributes"], worlds)
        return out

    def episodes(self, world: str | None = None) -> list[Episode]:
        attrs = self.episode_attrs()
        return [self.episode(e) for e, a in attrs.items() if world is None or a["world"] == world]

    # ---- splits ---------------------------------------------------------
    def splits(self) -> dict[str, list[str]]:
        """Split name -> world hashes; every world is 'train' until split."""
        splits = self.attrs.get("splits")
        return splits if splits else {"train": self.world_hashes(), "val": [], "test": []}

    def set_splits(self, splits: dict[str, list[str]]) -> None:
        known = set(self.world_hashes())
        seen: set[str] = set()
        for name, keys in splits.items():
            unknown = set(keys) - known
            if unknown:
                raise InputError(f"split {name!r} names worlds not in the store: {sorted(unknown)}", self.path)
            if seen & set(keys):
                raise InputError(f"split {name!r} overlaps another split", self.path)
            seen |= set(keys)
        self.update_attrs(splits=splits)

    def world_classes(self, key: str) -> set[int]:
        """The surface class ids (``worlds.classes``) of world ``key``'s patches."""
        return set(np.unique(self.world(key).patch_class).tolist())

    # ---- summary --------------------------------------------------------
    def info(self) -> dict:
        """Worlds, episodes, samples, hours, outcomes, episodes per robot (``robots``: the name recorded with each
        episode, "unrecorded" for stores collected before robots were recorded), episodes per exploration policy
        (``policies``: :func:`episode_policy`, :data:`NO_POLICY` for a drive that records none), worlds with hidden
        terrain multipliers, levels, classes of the worlds (``classes_seen``) and logged samples per class under the
        vehicle."""
        attrs = self.episode_attrs()
        samples = sum(int(a.get("steps", 0)) for a in attrs.values())
        outcomes: dict[str, int] = {}
        robots: dict[str, int] = {}
        policies: dict[str, int] = {}
        for a in attrs.values():
            outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
            policy = episode_policy(a) or NO_POLICY
            policies[policy] = policies.get(policy, 0) + 1
            robot = a["robot"].get("name", "unnamed") if isinstance(a.get("robot"), dict) else "unrecorded"
            robots[robot] = robots.get(robot, 0) + 1
        worlds = self.world_hashes()
        levels: dict[str, int] = {}
        classes: set[int] = set()
        hidden = 0
        for key in worlds:
            meta = self.world_meta(key)
            hidden += any(v != 1.0 for v in (meta.get("hidden") or {}).values())
            levels[meta["level"]] = levels.get(meta["level"], 0) + 1
            classes |= self.world_classes(key)
        driven = np.zeros(NUM_CLASSES, np.int64)
        for eid in attrs:
            ep = self.episode(eid)
            if ep.num_transitions:
                driven += np.bincount(self.world(ep.world).surface_at(ep.pose[:-1, :2])[0], minlength=NUM_CLASSES)
        return {"path": str(self.path), "worlds": len(worlds), "episodes": len(attrs),
                "incomplete_episodes": len(self.incomplete_episodes()), "samples": samples,
                "hours": samples * DT_S / 3600.0, "outcomes": dict(sorted(outcomes.items())),
                "robots": dict(sorted(robots.items())), "policies": dict(sorted(policies.items())),
                "hidden_terrain_worlds": hidden,
                "levels": levels, "classes_seen": sorted(classes),
                "samples_per_class": {CLASS_NAMES[c]: int(n) for c, n in enumerate(driven) if n},
                "splits": {k: len(v) for k, v in self.splits().items()}}
