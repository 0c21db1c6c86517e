"""Robots: the named ones (``robots.toml``), robot files, and the randomised family a model is trained on.

``--robot`` (``sim drive``, ``collect``, ``navigate``) takes one of

- a name from ``robots.toml``: ``nominal`` (the simulated Verti-4-Wheeler, :class:`VehicleConfig`'s
  defaults) or ``target`` (a heavier, weaker, slipperier robot with larger wheels, less steering, a
  steering trim error and one step of latency, outside the family's ranges in friction, torque and
  wheel radius: the robot no model is trained on);
- a JSON or TOML file of :class:`VehicleConfig` fields (a flat table; a field not given keeps its
  nominal value, an unknown one is refused);
- ``random`` or ``random:RANGES``: the family, one seeded draw per world (:data:`FAMILY_RANGES`,
  overridden name by name in the :mod:`vertiadaptor.ranges` syntax; ranges that could draw a robot outside
  ``vehicle.PHYSICAL_RANGES`` are refused when parsed).

A robot is recorded with what it drove (:func:`robot_record`) and is never an input of a model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import validate
from ..errors import InputError
from ..ranges import Ranges, draw, format_ranges, parse_ranges
from .vehicle import VehicleConfig

if TYPE_CHECKING:
    from ..worlds.world import World

ROBOTS_FILE = Path(__file__).with_name("robots.toml")
RANDOM = "random"
FAMILY_RANGES: Ranges = {
    "mass": (2.7, 5.1),
    "com_height": (0.0, 0.06),
    "friction": (0.6, 1.4),
    "torque": (0.4, 1.2),
    "free_speed": (60.0, 200.0),
    "radius": (0.85, 1.15),
    "steering": (20.0, 35.0),
    "offset": (-2.0, 2.0),
    "lag": (0.0, 0.15),
    "latency": (0.0, 1.0),
    "pose_noise": (0.0, 0.01),
    "attitude_noise": (0.0, 0.3),
}
"""the family's ranges: total mass kg (the chassis takes what the corners and wheels leave), the chassis centre
of mass above the box centre m, tyre friction scale, wheel torque limit N m, motor free speed rad/s, wheel radius
as a fraction of the nominal one (commands are still converted at the nominal radius), steering limit deg,
steering trim deg, steering servo lag s, latency in whole steps (the draw is rounded), pose noise m, attitude
noise deg. The nominal robot lies inside every range but the free speed (its torque is flat)."""


def _integral(field: dataclasses.Field) -> bool:
    return field.type in ("int", int)


_FIELDS = {f.name: f for f in dataclasses.fields(VehicleConfig)}


def named_robots() -> dict[str, VehicleConfig]:
    """Every robot of ``robots.toml`` by name."""
    with open(ROBOTS_FILE, "rb") as f:
        table = tomllib.load(f)
    return {name: robot_from_mapping({"name": name, **fields}, ROBOTS_FILE) for name, fields in table.items()}


def robot_from_mapping(values: dict, path: str | Path | None = None) -> VehicleConfig:
    """A robot from a mapping of :class:`VehicleConfig` fields; InputError naming ``path`` and the field on an
    unknown field, a wrong type or an impossible value."""
    if not isinstance(values, dict):
        raise InputError(f"a robot must be a table of VehicleConfig fields, got {type(values).__name__}", path)
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise InputError(f"unknown robot field(s) {', '.join(unknown)}; known: {', '.join(sorted(_FIELDS))}", path)
    kwargs = {}
    for name, value in values.items():
        field = _FIELDS[name]
        if name == "name":
            kwargs[name] = validate.text(value, name, path)
        elif name == "motor_free_speed_radps" and (value is None or value == math.inf):  # TOML has no null
            kwargs[name] = math.inf
        elif isinstance(field.default, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(field.default):
                raise InputError(f"{name} must be a list of {len(field.default)} numbers, got {value!r}", path)
            kwargs[name] = tuple(validate.number(x, f"{name}[{k}]", path) for k, x in enumerate(value))
        elif _integral(field):
            kwargs[name] = validate.integer(value, name, path, at_least=0)
        else:
            kwargs[name] = validate.number(value, name, path)
    try:
        return VehicleConfig(**kwargs)
    except InputError as e:
        raise InputError(e.problem, path) from None


def load_robot_file(path: str | Path) -> VehicleConfig:
    """A robot from a ``.json`` or ``.toml`` file (its name defaults to the file's stem)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such robot file", path)
    try:
        if path.suffix.lower() == ".toml":
            with open(path, "rb") as f:
                values = tomllib.load(f)
        elif path.suffix.lower() == ".json":
            values = json.loads(path.read_text())
        else:
            raise InputError("a robot file must end in .json or .toml", path)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"not a readable robot file ({type(e).__name__}: {e})", path) from None
    if isinstance(values, dict) and "name" not in values:
        values = {"name": path.name.split(".")[0], **values}
    return robot_from_mapping(values, path)


def family_robot(x: dict[str, float], name: str) -> VehicleConfig:
    """The family's robot of the parameters ``x`` (one value for each name of :data:`FAMILY_RANGES`);
    InputError of the field ``robot`` naming the parameter outside its physical range."""
    nominal = VehicleConfig()
    unsprung = nominal.total_mass_kg - nominal.chassis_mass_kg
    if x["mass"] <= unsprung:
        raise InputError(f"robot random: mass {x['mass']:g} kg leaves nothing for the chassis "
                         f"(corners and wheels weigh {unsprung:g} kg)", field="robot")
    try:
        return VehicleConfig(
            name=name, chassis_mass_kg=x["mass"] - unsprung,
            com_offset_z_m=x["com_height"], tyre_friction_scale=x["friction"], wheel_torque_limit_nm=x["torque"],
            motor_free_speed_radps=x["free_speed"], wheel_radius_m=nominal.wheel_radius_m * x["radius"],
            max_steer_rad=math.radians(x["steering"]), steer_offset_rad=math.radians(x["offset"]),
            steer_lag_s=x["lag"], latency_steps=int(round(x["latency"])), pose_noise_m=x["pose_noise"],
            attitude_noise_rad=math.radians(x["attitude_noise"]))
    except InputError as e:
        raise InputError(f"robot random: {e.problem}", field="robot") from None


def draw_robot(ranges: Ranges, seed: int) -> VehicleConfig:
    """One robot of the family (``ranges`` as :data:`FAMILY_RANGES`), seeded."""
    return family_robot(draw(ranges, np.random.default_rng(seed)), f"{RANDOM}-{seed & 0xFFFFFFFF:08x}")


def check_family(ranges: Ranges) -> Ranges:
    """``ranges`` if every robot they can draw is a valid one, else the InputError of the first invalid end. Each
    parameter sets its own fields, monotonically, so the robots of all lower and of all upper ends bound every
    draw."""
    for end in (0, 1):
        family_robot({name: bounds[end] for name, bounds in ranges.items()}, RANDOM)
    return ranges


@dataclass(frozen=True)
class RobotChoice:
    """What ``--robot`` asked for (:func:`parse_robot`): one robot (``fixed``), or the family (``ranges``) to draw a
    robot per world from. The command line parses a config field of this type from its flag's text
    (``vertiadaptor.commandline``: :meth:`from_flag`, ``spec``)."""

    spec: str
    """the text it was parsed from"""
    fixed: VehicleConfig | None = None
    ranges: Ranges | None = None

    @classmethod
    def from_flag(cls, text: str) -> RobotChoice:
        return parse_robot(text)

    def for_world(self, world: World, seed: int) -> VehicleConfig:
        """The robot that drives ``world``: the fixed robot, or the family's draw seeded by ``seed`` and the
        world's content hash. Callers differ in the seed: ``sim drive`` and ``collect`` give their config's
        seed, the navigation benchmark and route certification the world's own (``world.seed``)."""
        if self.fixed is not None:
            return self.fixed
        key = f"{seed}/{world.content_hash()}"
        digest = hashlib.sha256(f"robot/{format_ranges(self.ranges)}/{key}".encode()).digest()
        return draw_robot(self.ranges, int.from_bytes(digest[:8], "little") >> 1)

    def describe(self) -> dict:
        """JSON-able: the robot, or the family's ranges (what a resumed collection must repeat)."""
        if self.fixed is not None:
            return {"robot": robot_record(self.fixed)}
        return {"family": format_ranges(self.ranges)}


def parse_robot(text: str) -> RobotChoice:
    """``--robot NAME|FILE|random[:RANGES]`` (module docstring); InputError of the field ``robot``."""
    text = text.strip()
    if not text:
        raise InputError("robot is empty: give a named robot, a .json / .toml robot file or random[:RANGES]",
                         field="robot")
    if text == RANDOM or text.startswith(RANDOM + ":"):
        return RobotChoice(text, ranges=check_family(parse_ranges(text[len(RANDOM) + 1:], FAMILY_RANGES,
                                                                  "robot random", field="robot")))
    robots = named_robots()
    if text in robots:
        return RobotChoice(text, fixed=robots[text])
    if text.lower().endswith((".json", ".toml")) or Path(text).exists():
        return RobotChoice(text, fixed=load_robot_file(text))
    raise InputError(f"robot: {text!r} is not a named robot ({', '.join(sorted(robots))}), a .json / .toml "
                     f"robot file or {RANDOM}[:RANGES]", field="robot")


def robot_record(robot: VehicleConfig) -> dict:
    """JSON-able fields of ``robot`` (an infinite free speed as null); :func:`robot_from_mapping` reads it back."""
    record = dataclasses.asdict(robot)
    record["chassis_size_m"] = list(robot.chassis_size_m)
    if not math.isfinite(robot.motor_free_speed_radps):
        record["motor_free_speed_radps"] = None
    return record


NOMINAL = RobotChoice("nominal", fixed=named_robots()["nominal"])
"""``--robot nominal``: the default of every config's ``robot``"""
