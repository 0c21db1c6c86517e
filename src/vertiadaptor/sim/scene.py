"""Programmatic MJCF (``mujoco.MjSpec``) of the terrain and the 1/10-scale four-wheeler.

The scene is one height field (the world's heights) and one vehicle: a box
chassis on a free joint, four corners on vertical slide joints (springs), front
steering knuckles (hinges about z, position servos) and four wheels (hinges
about y, velocity servos, locked 4WD). Angles are radians
(``compiler.degree = False``). Terrain geoms collide only with vehicle geoms;
vehicle geoms never collide with each other. Wheels have a higher contact
priority than the terrain, so a wheel contact takes the wheel geom's friction,
solref, solimp and condim, which the simulator rewrites per control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .vehicle import GRAVITY, MAX_STEER_JOINT_RAD, WHEELS, VehicleConfig


@dataclass
class SceneIndex:
    """Ids into the compiled model the simulator needs."""

    chassis_body: int
    wheel_geoms: np.ndarray  # (4,)
    wheel_bodies: np.ndarray  # (4,)
    wheel_joints_qvel: np.ndarray  # (4,) dof addresses of the wheel hinges
    steer_actuators: np.ndarray  # (2,) fl, fr
    wheel_actuators: np.ndarray  # (4,)
    terrain_geom: int
    hfield_z0_m: float
    extra: dict = field(default_factory=dict)


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> list[float]:
    return [m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12]


def build_spec(world, vehicle: VehicleConfig, options: dict) -> tuple[mujoco.MjSpec, float]:
    """MjSpec of ``world``'s height field plus the vehicle. Returns (spec, hfield base z).

    ``options``: timestep, iterations, ls_iterations, cone ("elliptic" default or
    "pyramidal"); solver Newton and integrator implicitfast are fixed. The hfield's elevation data is
    written after compiling (see :func:`build_model`).

    Longer than 60 lines because it is the scene's one declaration, read top to bottom like MJCF (options,
    terrain, chassis, the four wheel assemblies, actuators, sensors); split, the parts would be read out of
    order.
    """
    v = vehicle
    spec = mujoco.MjSpec()
    spec.modelname = f"vertiadaptor-{world.name}"
    spec.compiler.degree = False  # compiler angle="radian"
    opt = spec.option
    opt.timestep = options["timestep"]
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.cone = (mujoco.mjtCone.mjCONE_PYRAMIDAL if options.get("cone") == "pyramidal"
                else mujoco.mjtCone.mjCONE_ELLIPTIC)
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND  # one vehicle: islands only cost time
    opt.iterations = int(options["iterations"])
    opt.ls_iterations = int(options["ls_iterations"])
    opt.gravity = [0.0, 0.0, -GRAVITY]
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    # ---- terrain: one height field, World grid convention (row = y, col = x) ----
    h = world.heights
    hmin, hmax = float(h.min()), float(h.max())
    zrange = max(hmax - hmin, 1e-3)
    n = world.n
    spec.add_hfield(name="terrain", nrow=n, ncol=n,
                    size=[world.half_m, world.half_m, zrange, max(1.0, 0.1 * zrange)],
                    userdata=np.zeros(n * n, np.float32))
    spec.add_material(name="terrain", rgba=[0.55, 0.5, 0.42, 1.0])
    spec.worldbody.add_geom(
        name="terrain", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
        pos=[0.0, 0.0, hmin], contype=1, conaffinity=0, priority=0, material="terrain",
        friction=[0.8, 0.005, 0.0])
    spec.worldbody.add_light(pos=[0, 0, hmax + 30.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)

    # ---- vehicle ----
    sx, sy, sz = v.chassis_size_m
    car = spec.worldbody.add_body(name="chassis", pos=[0, 0, hmax + 1.0])
    car.add_freejoint(name="root")
    car.explicitinertial = True
    car.mass = v.chassis_mass_kg
    car.ipos = [0.0, 0.0, v.com_offset_z_m]
    car.inertia = _box_inertia(v.chassis_mass_kg, sx, sy, sz)
    car.add_geom(name="chassis", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 2],
                 contype=0, conaffinity=1, rgba=[0.15, 0.35, 0.75, 1.0], mass=0.0)
    car.add_geom(name="deck", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.12, 0.07, 0.015],
                 pos=[-0.02, 0.0, sz / 2 + 0.015], contype=0, conaffinity=0, group=1,
                 rgba=[0.1, 0.1, 0.1, 1.0], mass=0.0)
    car.add_camera(name="chase", pos=[-1.0, 0.0, 0.45], xyaxes=[0, -1, 0, 0.35, 0, 0.94],
                   mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)

    r, hw = v.wheel_radius_m, v.wheel_half_width_m
    wheel_quat = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]  # cylinder axis -> y
    iw = [v.wheel_mass_kg * (3 * r * r + 4 * hw * hw) / 12, v.wheel_mass_kg * r * r / 2,
          v.wheel_mass_kg * (3 * r * r + 4 * hw * hw) / 12]
    ic = 1e-5
    for name, off in zip(WHEELS, v.wheel_offsets()):
        corner = car.add_body(name=f"corner_{name}", pos=off.tolist())
        corner.explicitinertial = True
        front = name.startswith("f")
        corner.mass = v.corner_mass_kg * (0.5 if front else 1.0)
        corner.inertia = [ic, ic, ic]
        corner.add_joint(name=f"susp_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                         stiffness=[v.spring_npm, 0, 0], damping=[v.spring_damping_nspm, 0, 0],
                         springref=-v.static_sag_m, limited=True,
                         range=[-v.suspension_travel_m, v.suspension_travel_m])
        parent = corner
        if front:
            knuckle = corner.add_body(name=f"knuckle_{name}")
            knuckle.explicitinertial = True
            knuckle.mass = v.corner_mass_kg * 0.5
            knuckle.inertia = [ic, ic, ic]
            knuckle.add_joint(name=f"steer_{name}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
                              damping=[0.05, 0, 0], armature=1e-4, limited=True,
                              range=[-MAX_STEER_JOINT_RAD, MAX_STEER_JOINT_RAD])
            parent = knuckle
        wheel = parent.add_body(name=f"wheel_{name}")
        wheel.explicitinertial = True
        wheel.mass = v.wheel_mass_kg
        wheel.inertia = iw
        wheel.add_joint(name=f"spin_{name}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                        armature=v.wheel_armature, damping=[0.001, 0, 0])
        wheel.add_geom(name=f"wheel_{name}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, hw, 0],
                       quat=wheel_quat, contype=0, conaffinity=1, priority=1, condim=3,
                       friction=[0.8, 0.005, 0.0], rgba=[0.08, 0.08, 0.08, 1.0], mass=0.0)
        wheel.add_geom(name=f"hub_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5 * r, hw + 0.001, 0.012],
                       contype=0, conaffinity=0, group=1, rgba=[0.9, 0.75, 0.1, 1.0], mass=0.0)

    for name in ("fl", "fr"):
        a = spec.add_actuator(name=f"steer_{name}", target=f"steer_{name}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=v.steer_kp, kv=v.steer_kv)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-MAX_STEER_JOINT_RAD, MAX_STEER_JOINT_RAD]
    for name in WHEELS:
        a = spec.add_actuator(name=f"drive_{name}", target=f"spin_{name}",
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_velocity(kv=v.wheel_kv)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-v.max_wheel_speed_radps, v.max_wheel_speed_radps]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-v.wheel_torque_limit_nm, v.wheel_torque_limit_nm]
    return spec, hmin


def build_model(world, vehicle: VehicleConfig, options: dict) -> tuple[mujoco.MjModel, SceneIndex]:
    """Compile the scene and write the (normalised) elevation data into the hfield."""
    spec, hmin = build_spec(world, vehicle, options)
    model = spec.compile()
    h = world.heights.astype(np.float64)
    zrange = float(model.hfield_size[0, 2])
    model.hfield_data[:] = ((h - hmin) / zrange).astype(np.float32).ravel()  # row i = y, col j = x

    def gid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def bid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    def aid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

    def dof(name: str) -> int:
        return int(model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    index = SceneIndex(
        chassis_body=bid("chassis"),
        wheel_geoms=np.array([gid(f"wheel_{w}") for w in WHEELS]),
        wheel_bodies=np.array([bid(f"wheel_{w}") for w in WHEELS]),
        wheel_joints_qvel=np.array([dof(f"spin_{w}") for w in WHEELS]),
        steer_actuators=np.array([aid("steer_fl"), aid("steer_fr")]),
        wheel_actuators=np.array([aid(f"drive_{w}") for w in WHEELS]),
        terrain_geom=gid("terrain"), hfield_z0_m=hmin)
    return model, index
