"""The robot: the 1/10-scale four-wheeler's description (:class:`VehicleConfig`) and its steering geometry.

Plain data, no MuJoCo: the models read the nominal geometry from here, and :mod:`.scene` builds the
MuJoCo model of a world and a robot from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import validate
from ..errors import InputError

GRAVITY = 9.81
WHEELS = ("fl", "fr", "rl", "rr")  # order of every per-wheel array
MAX_STEER_JOINT_RAD = 0.8
"""the steering knuckles' joint range and servo control range, rad"""
PHYSICAL_RANGES: dict[str, dict[str, float]] = {
    **{name: {"above": 0.0, "at_most": high} for name, high in (
        ("chassis_size_m", 2.0), ("chassis_mass_kg", 50.0), ("corner_mass_kg", 10.0), ("wheel_mass_kg", 10.0),
        ("wheelbase_m", 2.0), ("track_m", 2.0), ("wheel_radius_m", 0.5), ("wheel_half_width_m", 0.25),
        ("spring_npm", 1e5), ("suspension_travel_m", 0.5), ("steer_kp", 1e3), ("wheel_kv", 100.0),
        ("wheel_torque_limit_nm", 100.0), ("wheel_armature", 1.0), ("max_wheel_speed_radps", 1e3),
        ("command_radius_m", 0.5), ("tyre_friction_scale", 10.0), ("max_steer_rad", MAX_STEER_JOINT_RAD))},
    **{name: {"at_least": 0.0, "at_most": high} for name, high in (
        ("spring_damping_nspm", 1e4), ("steer_kv", 100.0), ("steer_lag_s", 2.0), ("pose_noise_m", 1.0),
        ("attitude_noise_rad", 0.5))},
    **{name: {"at_least": -high, "at_most": high} for name, high in (
        ("com_offset_z_m", 0.5), ("wheel_drop_m", 0.5), ("steer_offset_rad", 0.2))},
}
"""the range (``validate.number``'s bounds) of each number of a :class:`VehicleConfig` (each component of
``chassis_size_m``): the ground robots the simulator models, up to 2 m and 50 kg a chassis. Sizes, masses,
stiffnesses, gains and limits are positive; dampings, lags and noises may be 0; offsets are signed."""


@dataclass(frozen=True)
class VehicleConfig:
    """A robot: the Verti-4-Wheeler-like vehicle (docs/design.md section 4) and what a real one adds between the
    command and the motion (tyre grip, a motor curve, a speed-gain error, steering lag and offset, latency) and in
    what it logs (pose-estimate noise). Lengths m, masses kg, angles rad, times s. The defaults are the
    ``nominal`` robot; named robots and the randomised family are in :mod:`vertiadaptor.sim.robots`. None of
    these values is ever an input of a model."""

    name: str = "nominal"
    """what the robot is called in records (``dataset info``, results)"""
    chassis_size_m: tuple[float, float, float] = (0.42, 0.18, 0.10)
    """full box size (length, width, height)"""
    chassis_mass_kg: float = 2.6
    com_offset_z_m: float = 0.03
    """chassis centre of mass above the box centre (battery, computer and sensors ride on a top deck)"""
    corner_mass_kg: float = 0.05
    """unsprung mass per corner besides the wheel (upright / knuckle)"""
    wheel_mass_kg: float = 0.15
    wheelbase_m: float = 0.32
    track_m: float = 0.25
    wheel_radius_m: float = 0.06
    wheel_half_width_m: float = 0.0225
    wheel_drop_m: float = 0.045
    """wheel centre below the chassis box centre at the suspension's static position"""
    spring_npm: float = 800.0
    spring_damping_nspm: float = 20.0
    suspension_travel_m: float = 0.03
    """slide range +- this about the static (loaded) position"""
    max_steer_rad: float = math.radians(30.0)
    steer_kp: float = 10.0
    steer_kv: float = 0.3
    wheel_kv: float = 1.0
    """velocity servo gain, N m s/rad"""
    wheel_torque_limit_nm: float = 1.2
    wheel_armature: float = 5e-4
    """reflected motor/gear inertia on each wheel hinge, kg m^2"""
    max_wheel_speed_radps: float = 80.0
    motor_free_speed_radps: float = math.inf
    """the motor's torque-speed curve: the driving torque available at wheel speed w is
    ``wheel_torque_limit_nm * max(0, 1 - |w| / motor_free_speed_radps)`` (braking keeps the full limit); inf = a
    flat torque limit"""
    command_radius_m: float = 0.06
    """the wheel radius the robot's software converts speed commands with (speed / this = wheel speed): a wheel
    of another radius gives a speed-gain error of ``wheel_radius_m / command_radius_m``"""
    tyre_friction_scale: float = 1.0
    """multiplies every patch's sliding friction under this robot's tyres"""
    steer_offset_rad: float = 0.0
    """steering trim error added to every steering angle (positive = left)"""
    steer_lag_s: float = 0.0
    """first-order lag (time constant) of the steering servo's set point; 0 = none"""
    latency_steps: int = 0
    """whole control steps between a command and the motors acting on it (the car holds zero before)"""
    pose_noise_m: float = 0.0
    """standard deviation of white noise on the logged x, y, z"""
    attitude_noise_rad: float = 0.0
    """standard deviation of white noise on the logged roll, pitch, yaw"""

    def __post_init__(self):
        validate.text(self.name, "name")
        for name, bounds in PHYSICAL_RANGES.items():
            value = getattr(self, name)
            for k, x in enumerate(value) if isinstance(value, tuple) else [(None, value)]:
                validate.number(x, name if k is None else f"{name}[{k}]", **bounds)
        validate.integer(self.latency_steps, "latency_steps", at_least=0, at_most=10)
        if not (self.motor_free_speed_radps > 0):  # inf allowed: a flat torque limit
            raise InputError(f"motor_free_speed_radps must be positive, got {self.motor_free_speed_radps!r}")

    @property
    def total_mass_kg(self) -> float:
        return self.chassis_mass_kg + 4 * (self.corner_mass_kg + self.wheel_mass_kg)

    @property
    def static_sag_m(self) -> float:
        """Spring compression carrying the chassis (sprung mass) at rest on level ground."""
        return self.chassis_mass_kg * GRAVITY / (4 * self.spring_npm)

    @property
    def ride_height_m(self) -> float:
        """Chassis box centre above level ground at rest (rigid ground)."""
        return self.wheel_radius_m + self.wheel_drop_m

    def wheel_offsets(self) -> np.ndarray:
        """(4, 3) wheel centres in the chassis frame, order ``WHEELS``."""
        a, b, z = self.wheelbase_m / 2, self.track_m / 2, -self.wheel_drop_m
        return np.array([[a, b, z], [a, -b, z], [-a, b, z], [-a, -b, z]])


def ackermann(steer_rad: float, wheelbase_m: float, track_m: float) -> tuple[float, float]:
    """(left, right) front wheel angles for a centre steering angle; positive turns left."""
    t = math.tan(steer_rad)
    if abs(t) < 1e-9:
        return 0.0, 0.0
    a = wheelbase_m * t
    return math.atan(a / (wheelbase_m - 0.5 * track_m * t)), math.atan(a / (wheelbase_m + 0.5 * track_m * t))
