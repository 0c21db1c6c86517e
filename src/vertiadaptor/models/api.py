"""The Python API a user's own planner calls: load a run, adapt it, save and reload the adaptation, roll out.

    run = load(RUN, device="cpu")                                      a trained run of any registered method
    run = load("pretrained")                                           the prior shipped with the package
    examples = examples_from_arrays(poses (M+1, 6), controls (M, 2), codes (M, E))
    examples, window = episode_examples(run, DATASET, EPISODE, start_s=0.0, seconds=28.1)
    predictor = adapt(run, examples)                                   the adapted predictor
    save_adapted(OUT, run, predictor, record)  /  run, predictor, record = load_adapted(OUT)
    terrain = terrain_codes(run, world, precision="fp32")              poses (..., 6) -> codes (..., E), exact
    field = terrain_field(run, world, FieldConfig(region=...))         the same, encoded once on a lattice
    world = world_from_heights(heights (n, n), cell_m)                 a World of a height grid
    poses = rollout(predictor, x0 (6,) | (K, 6), controls (K, H, 2), terrain, precision="fp32")  (K, H+1, 6)
    dynamics = MPPIDynamics(predictor, field, precision="fp32")        pytorch_mppi's dynamics(state, action)

``precision`` is a ``devices.Precision`` everywhere (``auto``, ``fp32``, ``bf16``), resolved once on the run's
device (``devices.resolve_precision``: auto is bf16 only where the hardware multiplies bf16).

An episode window is cut exactly as evaluation cuts its buffer (:func:`episode_transitions`, which
``evaluate.protocol`` uses too), with the codes the store caches under the run's embedding key. ``adapt``
writes nothing; ``vertiadaptor adapt`` is :func:`episode_examples`, :func:`adapt` and :func:`save_adapted`.
An ADAPTED folder holds ``adapted.safetensors`` (``predictor.adapted_state()``: VA the coefficients, a
baseline its adapted parameters) and ``adapted.json`` (the run's path and model sha256, the method, where the
examples came from, the adaptation settings, wall time, the tensors' sha256), written in that order; its paths
are relative to the ADAPTED folder unless given absolute (``files.recorded_path``), so that the folder, the run
and the store can move together.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import validate
from ..checkpoints import MODEL_META, tensors_digest
from ..control import DT_S
from ..dataset.contract import RAW_EMBED_DIM, TrajectoryBatch, Transitions
from ..dataset.sampler import EpisodeArrays, episode_window, stack_windows, upright_prefix
from ..dataset.store import DatasetStore
from ..devices import Precision, precision_autocast, resolve_precision, select_device
from ..embed.encoding import TerrainEncoder
from ..embed.field import EmbeddingField, FieldConfig
from ..errors import InputError
from ..files import read_json, read_tensors, recorded_path, resolve_recorded, write_json, write_tensors
from ..worlds.classes import CLASSES, Hardness
from ..worlds.world import World
from .checkpoint import Run, load_run, run_folder, training_store
from .metrics import lookup_rollout
from .predictor import Predictor

ADAPTED_WEIGHTS, ADAPTED_META = "adapted.safetensors", "adapted.json"
FORMAT = "vertiadaptor.adapted/1"
Terrain = Callable[[torch.Tensor], torch.Tensor]
"""poses ``(..., 6)`` -> terrain codes ``(..., E)``"""


def load(run_dir: str | Path, device: str = "cpu") -> Run:
    """The run of ``run_dir`` (``checkpoint.load_run``; ``pretrained``: the prior shipped with the package,
    ``checkpoint.run_folder``) on ``device`` (``auto``, ``cpu``, ``cuda[:N]``), in eval mode; InputError naming
    the folder when it is not a run."""
    run_dir = run_folder(run_dir)
    if run_dir.is_dir() and not (run_dir / MODEL_META).exists():
        raise InputError("not a run directory: it has no model.json (train one with `vertiadaptor train`)", run_dir)
    run = load_run(run_dir, select_device(device))
    run.model.eval()
    run.meta["run_dir"] = str(run_dir)
    return run


def episode_transitions(episode: EpisodeArrays, start: int, steps: int) -> Transitions:
    """Transitions ``start .. start + steps - 1`` of ``episode`` (``dataset.sampler.episode_window``) as float32
    ``(steps, ·)``, each with the pose before it (an episode's first pose before its first transition) and the
    ``COMMAND_HISTORY`` commands before it (zeros before the episode's first)."""
    window = stack_windows([episode_window(episode, start, steps)])  # each (1, ·)
    return TrajectoryBatch(*(t[None] for t in window[:3]), None, *(t[None] for t in window[3:])).transitions() \
        .problem(0)


def examples_from_arrays(poses, controls, codes=None) -> Transitions:
    """Adaptation examples ``(M, ·)`` from one contiguous drive: world poses ``(M+1, 6)``, controls ``(M, 2)``
    [steer, speed] and terrain codes ``(M, E)`` at the poses they start from (None: zeros, for runs trained
    without terrain input); the drive starts at rest. ValueError for other shapes or non-finite values."""
    poses, controls = np.asarray(poses, np.float64), np.asarray(controls, np.float32)
    codes = np.zeros((len(controls), RAW_EMBED_DIM), np.float32) if codes is None else np.asarray(codes, np.float32)
    if poses.ndim != 2 or poses.shape[1] != 6 or controls.shape != (len(poses) - 1, 2) or len(controls) < 1 \
            or codes.ndim != 2 or len(codes) != len(controls):
        raise ValueError(f"expected poses (M+1, 6), controls (M, 2), codes (M, E) with M >= 1; got "
                         f"{poses.shape}, {controls.shape}, {codes.shape}")
    if not (np.isfinite(poses).all() and np.isfinite(controls).all() and np.isfinite(codes).all()):
        raise ValueError("poses, controls and codes must be finite")
    return episode_transitions(EpisodeArrays(poses, controls, codes), 0, len(controls))


def embedding_key(run: Run) -> str | None:
    """The store cache key of the codes the run was trained on (model.json ``data.embeddings``; None: zeros);
    InputError naming the model.json for a run trained on the synthetic family."""
    data = run.meta.get("data") or {}
    if data.get("source") == "synthetic":
        raise InputError("the run was trained on the synthetic family, not on a dataset's terrain codes",
                         Path(run.meta.get("run_dir", ".")) / "model.json")
    return data.get("embeddings")


def _encode_hint(run: Run) -> str:
    """The ``vertiadaptor embed encode`` options that cache the run's codes: its SWAE checkpoints
    (:func:`_swae_paths`), where they can be found."""
    ckpts = _swae_paths(run)
    bf16 = " --precision bf16" if (run.meta.get("swae") or {}).get("precision") == "bf16" else ""
    return f"--elevation {ckpts[0]} --semantic {ckpts[1]}{bf16}" if ckpts else "--elevation CKPT --semantic CKPT"


def _swae_paths(run: Run) -> tuple[Path, Path] | None:
    """(elevation, semantic) checkpoint paths of the run's embedding key: a packed run's own (model.json
    ``swae``, relative to the run), else as its training store's cache records them."""
    run_dir = run.meta.get("run_dir", ".")
    own = run.meta.get("swae")
    if isinstance(own, dict) and all(isinstance(own.get(m), str) for m in ("elevation", "semantic")):
        return resolve_recorded(own["elevation"], run_dir), resolve_recorded(own["semantic"], run_dir)
    store = training_store(run.meta, run_dir)
    try:
        return None if store is None else DatasetStore(store).embedding_checkpoints(embedding_key(run))
    except (InputError, OSError):
        return None


def read_episode(store: DatasetStore, episode_id: str, key: str | None) -> EpisodeArrays:
    """An episode as training and evaluation read it (``dataset.sampler.load_world_episodes``: cut at the onset
    of a flip) with the codes cached under ``key`` (None: zeros); InputError naming the store for an unknown
    episode or one without codes under ``key``."""
    attrs = store.episode_attrs()
    if episode_id not in attrs:
        shown = ", ".join(sorted(attrs)[:5]) + (", ..." if len(attrs) > 5 else "")
        raise InputError(f"no episode {episode_id!r} (have {len(attrs)}: {shown or 'none'})", store.path)
    ep = store.episode(episode_id)
    n = upright_prefix(ep.pose)
    codes = np.zeros((n, RAW_EMBED_DIM), np.float32) if key is None else store.read_embeddings(key, episode_id)[:n]
    return EpisodeArrays(ep.pose[:n], ep.control[:max(n - 1, 0)], codes, str(attrs[episode_id].get("world_name", "")))


@dataclasses.dataclass(frozen=True)
class EpisodeWindow:
    """Where examples came from: the store, the episode, its first step, steps and seconds."""

    data: str
    episode: str
    start_step: int
    steps: int
    seconds: float
    embeddings: str | None


def episode_examples(run: Run, data: str | Path, episode_id: str, start_s: float = 0.0,
                     seconds: float | None = 28.1) -> tuple[Transitions, EpisodeWindow]:
    """The examples of ``seconds`` (None: to the episode's end) of episode ``episode_id`` of the store ``data``
    from ``start_s`` on (steps of 0.1 s, rounded), with the codes cached under the run's embedding key, and
    the window. InputError naming the store for an unknown episode, an episode without the run's codes (with
    the ``embed encode`` to run) or a window past the episode's usable transitions."""
    store = DatasetStore(data)
    key = embedding_key(run)
    if key is not None and episode_id in store.episode_attrs() and not store.has_embeddings(key, episode_id):
        raise InputError(f"episode {episode_id!r} has no terrain codes under the run's embedding key {key}; run "
                         f"`vertiadaptor embed encode --data {data} {_encode_hint(run)}`", store.path)
    ep = read_episode(store, episode_id, key)
    validate.number(start_s, "start_s", at_least=0)
    if seconds is not None:
        validate.number(seconds, "seconds", above=0)
    usable = len(ep.control)

    def misfit(window: str) -> InputError:
        return InputError(f"a window of {window} does not fit episode {episode_id!r}, which has {usable} usable "
                          f"transitions ({usable * DT_S:.1f} s)", store.path)

    if not math.isfinite((start_s + (seconds or 0.0)) / DT_S):  # 1e308 s: more steps than a float holds
        raise misfit(f"{'the rest' if seconds is None else f'{seconds:g} s'} from {start_s:g} s")
    start = round(start_s / DT_S)
    steps = usable - start if seconds is None else round(seconds / DT_S)
    if steps < 1 or start + steps > usable:
        raise misfit(f"{steps} transitions from step {start}")
    return episode_transitions(ep, start, steps), EpisodeWindow(str(data), episode_id, start, steps,
                                                                round(steps * DT_S, 6), key)


def adaptation_settings(run: Run) -> dict:
    """The model config's adaptation settings (its ``adaptation``), VA's ridge as applied under its own name,
    ``adaptation_ridge`` (``VAConfig.adaptation_ridge``: ``adaptation.ridge``, else the training ``ridge``)."""
    config = run.model.config
    out = dataclasses.asdict(config.adaptation)
    if hasattr(config, "adaptation_ridge"):
        del out["ridge"]
        out["adaptation_ridge"] = config.adaptation_ridge
    return out


def adapt(run: Run, examples: Transitions) -> Predictor:
    """The predictor of ``run`` adapted on ``examples`` ``(M, ·)`` (``run.model.adapt``; any method)."""
    return run.model.adapt(examples)


def save_adapted(out: str | Path, run: Run, predictor: Predictor, record: dict | None = None) -> dict:
    """Write ``out/adapted.safetensors`` (``predictor.adapted_state()``) then ``out/adapted.json`` (the run, its
    method and adaptation settings, ``record``, the tensors' sha256), each atomically; returns the JSON."""
    out = Path(out)
    tensors = {k: v.detach().cpu() for k, v in predictor.adapted_state().items()}
    digest = tensors_digest(tensors)
    run_path = run.meta.get("run_dir")
    meta = {"format": FORMAT, "run": {"path": None if run_path is None else recorded_path(run_path, out),
                                      "sha256": run.meta.get("sha256"), "step": run.step},
            "method": run.method, "adaptation": adaptation_settings(run),
            "adapt_steps": int(predictor.adapt_steps), **(record or {}), "sha256": digest}
    out.mkdir(parents=True, exist_ok=True)
    write_tensors(out / ADAPTED_WEIGHTS, tensors, {"format": FORMAT, "sha256": digest})
    write_json(out / ADAPTED_META, meta)
    return meta


def load_adapted(folder: str | Path, device: str = "cpu", run_dir: str | Path | None = None
                 ) -> tuple[Run, Predictor, dict]:
    """The run (``run_dir``, else the path ``adapted.json`` records), the adapted predictor and the JSON of an
    ADAPTED folder. InputError naming the file for a folder that is not one, tensors that do not match the
    JSON's sha256, a run whose model is not the one adapted, or tensors that do not fit the model."""
    folder = Path(folder)
    meta_path = folder / ADAPTED_META
    if not folder.is_dir():
        raise InputError("no such adapted folder (make one with `vertiadaptor adapt`)", folder)
    meta = validate.mapping(read_json(meta_path), "adapted.json", meta_path)
    if meta.get("format") != FORMAT:
        raise InputError(f"not a {FORMAT} file (format {meta.get('format')!r})", meta_path)
    validate.has_keys(meta, ("run", "method", "sha256"), "adapted.json", meta_path)
    recorded = validate.mapping(meta["run"], "run", meta_path)
    run = load(run_dir if run_dir is not None else
               resolve_recorded(validate.text(recorded.get("path"), "run.path", meta_path), folder), device)
    if run.meta.get("sha256") != recorded.get("sha256") or run.method != meta["method"]:
        raise InputError(f"adapted from the {meta['method']} run {recorded.get('path')} (sha256 "
                         f"{recorded.get('sha256')}), not from {run.meta['run_dir']} ({run.method}, sha256 "
                         f"{run.meta.get('sha256')})", meta_path)
    state = read_tensors(folder / ADAPTED_WEIGHTS)
    if tensors_digest(state) != meta["sha256"]:
        raise InputError("the tensors do not match adapted.json's sha256 (written by another adaptation?)",
                         folder / ADAPTED_WEIGHTS)
    with validate.naming(folder / ADAPTED_WEIGHTS):
        predictor = run.model.load_adapted_state(state)
    predictor.adapt_steps = int(meta.get("adapt_steps", 0))
    return run, predictor, meta


def adapt_episode(run: Run, data: str | Path, episode_id: str, start_s: float = 0.0, seconds: float | None = 28.1,
                  out: str | Path | None = None) -> tuple[Predictor, dict]:
    """Adapt ``run`` on a window of an episode (:func:`episode_examples`) and, with ``out``, save it
    (:func:`save_adapted`); returns the predictor and the record (window, wall time)."""
    examples, window = episode_examples(run, data, episode_id, start_s, seconds)
    started = time.perf_counter()
    predictor = adapt(run, examples)
    if run.model.delta_scale.device.type == "cuda":
        torch.cuda.synchronize(run.model.delta_scale.device)
    record = {"data": window.data if out is None else recorded_path(window.data, out), "episode": window.episode,
              "embeddings": window.embeddings,
              "window": {"start_step": window.start_step, "steps": window.steps, "seconds": window.seconds},
              "adapt_wall_s": time.perf_counter() - started}
    if out is not None:
        record = save_adapted(out, run, predictor, record)
    return predictor, record


def terrain_codes(run: Run, world: World, elevation: str | Path | None = None, semantic: str | Path | None = None,
                  precision: Precision = "fp32") -> Terrain:
    """Poses ``(..., 6)`` -> the terrain codes ``(..., 128)`` of ``world`` through the run's SWAEs (the
    checkpoints given, else the run's own or those its training store's cache records), on the run's device,
    each pose's patch cut and encoded on every call, the networks in ``precision``; zeros for a run trained
    without terrain input. InputError when the checkpoints (and ``precision``: its codes have a cache key of their
    own) do not give the codes the run was trained on."""
    encoder = _run_encoder(run, elevation, semantic, precision)
    device = run.model.delta_scale.device
    if encoder is None:
        return lambda poses: torch.zeros(*poses.shape[:-1], RAW_EMBED_DIM, device=device)

    def codes(poses: torch.Tensor) -> torch.Tensor:
        flat = poses.detach().reshape(-1, 6).float()
        return encoder.encode_poses(world, flat.cpu()).reshape(*poses.shape[:-1], -1)
    return codes


def terrain_field(run: Run, world: World, config: FieldConfig | None = None, elevation: str | Path | None = None,
                  semantic: str | Path | None = None, precision: Precision = "fp32") -> EmbeddingField | None:
    """The run's codes of ``world`` encoded once on the (x, y, yaw) lattice of ``config`` (default
    ``FieldConfig()``: the whole world at 0.5 m x 16 headings) and interpolated at any pose
    (``embed.field.EmbeddingField``: poses ``(..., 6)`` -> codes ``(..., 128)``, on the run's device); the
    SWAEs as :func:`terrain_codes` finds them. None for a run trained without terrain input (the planners pass
    zeros). InputError when the checkpoints (and ``precision``) do not give the codes the run was trained on."""
    encoder = _run_encoder(run, elevation, semantic, precision)
    if encoder is None:
        return None
    return EmbeddingField.build(encoder, world, config).to(run.model.delta_scale.device)


def _run_encoder(run: Run, elevation: str | Path | None, semantic: str | Path | None,
                 precision: Precision) -> TerrainEncoder | None:
    """The run's two SWAEs (the checkpoints given, else :func:`_swae_paths`) on its device, in ``precision``
    resolved there; None for a run trained without terrain input."""
    key = embedding_key(run)
    if key is None:
        return None
    paths = (elevation, semantic) if elevation is not None and semantic is not None else _swae_paths(run)
    if paths is None:
        raise InputError("neither the run nor its training store says where its SWAE checkpoints are; give them "
                         "(elevation=..., semantic=...)", Path(run.meta["run_dir"]) / "model.json")
    encoder = TerrainEncoder(*paths, device=run.model.delta_scale.device, precision=precision)
    if encoder.key != key:
        raise InputError(f"the run was trained on codes {key}, these checkpoints in {encoder.precision} give "
                         f"{encoder.key}", paths[0])
    return encoder


def world_from_heights(heights, cell_m: float, surface: str = "dirt", name: str = "grid") -> World:
    """A rigid World of a square height grid ``(n, n)`` (m; ``heights[i, j]`` at x = -size/2 + j cell_m,
    y = -size/2 + i cell_m, the world centred on the origin), one surface class everywhere."""
    heights = np.asarray(heights, np.float32)
    by_name = {c.name: c for c in CLASSES}
    if surface not in by_name:
        raise InputError(f"unknown surface {surface!r} (known: {', '.join(by_name)})")
    size = (heights.shape[0] - 1) * cell_m if heights.ndim == 2 else 0.0
    p = max(1, math.ceil(size / 8.0))
    cls = by_name[surface]
    world = World(heights=heights, patch_class=np.full((p, p), cls.id, np.uint8),
                  patch_friction=np.full((p, p), cls.friction_mean, np.float32),
                  patch_hardness=np.full((p, p), Hardness.RIGID, np.int8), level="low", seed=0, name=name,
                  kind="rigid", cell_m=float(cell_m), source="grid")
    world.validate()
    return world


def rollout(predictor: Predictor, x0: torch.Tensor, controls: torch.Tensor, terrain: Terrain | torch.Tensor | None,
            previous_pose: torch.Tensor | None = None, precision: Precision = "fp32",
            previous_controls: torch.Tensor | None = None) -> torch.Tensor:
    """World poses ``(K, H+1, 6)`` (float32, on the predictor's device) of K control sequences ``(K, H, 2)``
    from the pose ``x0`` ``(6,)`` or ``(K, 6)``. ``terrain``: a lookup (:func:`terrain_codes`) called at every
    predicted pose, as a planner does; codes ``(K, H, E)`` fixed in advance; or None (zeros).
    ``previous_pose`` ``(6,)`` / ``(K, 6)``: the pose one step before ``x0`` (velocity-aware methods; None: at
    rest). ``precision``: ``fp32``, ``bf16`` (the predictor under bfloat16 autocast; poses stay float32) or
    ``auto`` (``devices.resolve_precision``). ``previous_controls`` ``(n, 2)`` / ``(K, n, 2)``: the commands
    applied before ``x0``, oldest first (methods with a command history of n need at least n)."""
    device = _device_of(predictor)
    controls = torch.as_tensor(controls, dtype=torch.float32).to(device)
    if controls.ndim != 3 or controls.shape[-1] != 2:
        raise ValueError(f"controls must be (K, H, 2), got {tuple(controls.shape)}")
    K, H = controls.shape[:2]
    x = torch.as_tensor(x0, dtype=torch.float32).to(device).expand(K, 6)
    before = None if previous_pose is None else torch.as_tensor(previous_pose, dtype=torch.float32).to(device) \
        .expand(K, 6)
    commands = None if previous_controls is None else \
        torch.as_tensor(previous_controls, dtype=torch.float32).to(device).expand(K, -1, 2)
    with torch.no_grad(), precision_autocast(resolve_precision(precision, device), device):
        if not callable(terrain):
            codes = torch.zeros(K, H, RAW_EMBED_DIM, device=device) if terrain is None else \
                torch.as_tensor(terrain, dtype=torch.float32).to(device)
            return predictor.rollout(x, controls, codes, before, commands).float()
        return lookup_rollout(predictor, x, controls, terrain, before, commands)


def _device_of(predictor: Predictor) -> torch.device:
    model = getattr(predictor, "model", None)
    return model.delta_scale.device if model is not None else torch.device("cpu")


class MPPIDynamics:
    """``dynamics(state (..., nx), action (..., 2)) -> next state (..., nx)``, the interface of
    ``pytorch_mppi.MPPI``, over ``predictor.predict`` (no gradients), with the terrain codes looked up at each
    step's start pose (``terrain``: an :class:`EmbeddingField` or any lookup; None: zeros), as ``plan.MPPI``
    does. The next state has the state's dtype and device; the predictor runs on its own device in
    ``precision``, resolved there once (``self.precision``: fp32, or bf16 autocast with float32 poses).

    The flat state carries what the predictor reads (its ``motion_input`` and ``command_history``)::

        [pose (6) | previous pose (6), velocity-aware predictors | last n commands, oldest first (2 n), -hist]

    so ``nx`` = 6, 12 or 12 + 2 n for the registry's methods. A step moves the pose into the previous pose and
    appends the action to the commands. Build the start state with :meth:`state`, read poses with :meth:`pose`.
    Only these are carried across steps: an adapted bicycle's speed lag is not (each step is a ``predict``
    step at its steady speed, as in ``plan.MPPI`` with terrain)."""

    def __init__(self, predictor: Predictor, terrain: Terrain | None = None, precision: Precision = "fp32"):
        self.predictor, self.terrain = predictor, terrain
        self.motion = predictor.motion_input
        self.commands = predictor.command_history
        self.nx = 6 + 6 * self.motion + 2 * self.commands
        self.device = _device_of(predictor)
        self.precision = resolve_precision(precision, self.device)

    def state(self, pose: torch.Tensor, previous_pose: torch.Tensor | None = None,
              previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """The flat state ``(nx,)`` (or ``(K, nx)``) of world pose ``(6,)`` / ``(K, 6)``, the pose one step
        before it (None: the pose itself, at rest) and the commands applied before it ``(m, 2)`` / ``(K, m, 2)``,
        oldest first, of which it keeps the last n (None: zeros, at rest under a zero command), float32."""
        pose = torch.as_tensor(pose, dtype=torch.float32)
        parts = [pose]
        if self.motion:
            parts.append(pose if previous_pose is None else
                         torch.as_tensor(previous_pose, dtype=torch.float32).expand_as(pose))
        if self.commands:
            commands = torch.zeros(*pose.shape[:-1], self.commands, 2) if previous_controls is None else \
                torch.as_tensor(previous_controls, dtype=torch.float32)
            if commands.shape[-1] != 2 or commands.shape[-2] < self.commands:
                raise ValueError(f"previous_controls must be (m, 2) with m >= {self.commands}, got "
                                 f"{tuple(commands.shape)}")
            parts.append(commands[..., -self.commands:, :].expand(*pose.shape[:-1], -1, -1).flatten(-2))
        return torch.cat(parts, -1)

    def pose(self, state: torch.Tensor) -> torch.Tensor:
        """World poses ``(..., 6)`` of states ``(..., nx)``."""
        return state[..., :6]

    def previous_pose(self, state: torch.Tensor) -> torch.Tensor | None:
        """The poses one step before ``(..., 6)`` (None for a pose-only predictor)."""
        return state[..., 6:12] if self.motion else None

    def previous_controls(self, state: torch.Tensor) -> torch.Tensor | None:
        """The last n commands ``(..., n, 2)``, oldest first (None without a command history)."""
        start = 6 + 6 * self.motion
        return state[..., start:].unflatten(-1, (self.commands, 2)) if self.commands else None

    def __call__(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next states ``(..., nx)`` of states ``(..., nx)`` under actions ``(..., 2)`` [steer, speed]."""
        if state.shape[-1] != self.nx or action.shape[-1] != 2 or state.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"dynamics expects state (..., {self.nx}) and action (..., 2) of the same batch, got "
                             f"{tuple(state.shape)}, {tuple(action.shape)}")
        flat = state.reshape(-1, self.nx).to(self.device, torch.float32)
        u = action.reshape(-1, 2).to(self.device, torch.float32)
        pose, before, commands = self.pose(flat), self.previous_pose(flat), self.previous_controls(flat)
        with torch.no_grad(), precision_autocast(self.precision, self.device):
            codes = torch.zeros(len(flat), RAW_EMBED_DIM, device=self.device) if self.terrain is None else \
                self.terrain(pose).to(self.device)
            parts = [self.predictor.predict(pose, u, codes, before, commands).float()]
        if self.motion:
            parts.append(pose)
        if self.commands:
            parts.append(torch.cat([commands[:, 1:], u[:, None]], 1).flatten(1))
        return torch.cat(parts, -1).reshape(state.shape).to(state)
