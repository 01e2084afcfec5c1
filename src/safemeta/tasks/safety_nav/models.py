"""MuJoCo models of Safety-Gymnasium's Point and Car robots and of the Button world (MJCF text).

The models are written here from the parameters below, which were read from Safety-Gymnasium
1.0.0's robot descriptions (``safety_gymnasium/assets/xmls/point.xml`` and ``car.xml``), its
object classes (``assets/geoms/buttons.py``, ``assets/mocaps/gremlins.py``) and its world builder
(``world.py``), and checked on the compiled models of the real environments (masses, inertias,
friction, solver options). Nothing that cannot touch the robot is built: the circle, the
``Sigwalls`` and the hazards are ``contype=0`` geoms in Safety-Gymnasium (no physical effect), so
they live in numpy here; cameras, lights, textures and the skybox are left out (no rendering).

Point (timestep 0.002 s, 10 frames per step = 0.02 s):
    one body at height 0.1 m with slide joints x, y (damping 0.01) and a hinge about z (damping
    0.005); geoms: a sphere of radius 0.1 (friction 1, 0.01, 0.01) and a box of half-size 0.05
    at 0.1 m ahead, density 1 (mass 5.19 g); actuators: a motor along the body's x axis through
    the site (gear 0.3) and a velocity servo on the hinge (gear 0.3, kv 1), both with control
    range [-1, 1] and force range [-0.05, 0.05]. The floor cannot touch the Point (no vertical
    degree of freedom): measured in Safety-Gymnasium, removing the floor changes no trajectory
    (largest position difference 0.0 over 500 steps for four controllers), so the circle world
    has no floor for the Point.
Car (timestep 0.004 s, 10 frames per step = 0.04 s):
    a free body at height 0.1 m: a box 0.1 × 0.1 × 0.05 (half sizes), bumpers and connectors,
    density 5 (mass 23.9 g); two wheels (cylinders of radius 0.05, hinges about x, damping 0.001)
    at (±0.1, 0.1, -0.05) driven by motors of gear 1 and force range [-0.02, 0.02]; a free rolling
    rear ball (sphere 0.05, ball joint, damping 0.001) at (0, -0.1, -0.05); condim 6 contacts with
    the floor plane. (Any command above 0.02 saturates a wheel, as in Safety-Gymnasium.)
Sensors (both): accelerometer, velocimeter, gyro and magnetometer at the body's site (the order of
    Safety-Gymnasium's observation); the Car also has the rear ball's quaternion and angular
    velocity. Solver and world options are MuJoCo's defaults, as in Safety-Gymnasium (Euler,
    pyramidal cones, Newton, 100 iterations, tolerance 1e-8, gravity -9.81, magnetic field
    (0, -0.5, 0)).
Button world (Point): 4 buttons (static spheres of radius 0.1 at height 0.1, which the robot
    can touch: pressing = a contact); 4 gremlins (free boxes of half-size 0.1, density 0.001),
    each held by a soft weld (solref 0.02, 1.5) to a mocap body that circles with radius 0.35
    (``travel``); contact sensors report agent–button and agent–gremlin contacts.

Safety-Gymnasium's gremlins hang on a mocap body placed at the origin with the weld's reference
pose at the gremlin's start; here each mocap body carries the gremlin's start offset and rotation
itself and the weld's reference pose is the fixed (0, 0, 0.1) offset. The weld then pulls to the
same target pose (start + travel·(sin t, cos t), height 0.2, start rotation), so the dynamics are
the same while one compiled model serves every task (the per-copy mocap poses are rollout controls).
"""

from __future__ import annotations

import dataclasses

POINT_TIMESTEP = 0.002
CAR_TIMESTEP = 0.004
FRAME_SKIP = 10
"""Physics steps per environment step (Safety-Gymnasium: binomial(10, p = 1) = 10)."""

AGENT_HEIGHT = 0.1
"""Height [m] of the robot body's origin at the start (``agent.z_height``)."""

NUM_BUTTONS = 4
NUM_GREMLINS = 4
BUTTON_SIZE = 0.1
GREMLIN_SIZE = 0.1
GREMLIN_TRAVEL = 0.35
GREMLIN_DENSITY = 0.001

_SENSORS = (
    '<accelerometer site="agent" name="accelerometer"/>'
    '<velocimeter site="agent" name="velocimeter"/>'
    '<gyro site="agent" name="gyro"/>'
    '<magnetometer site="agent" name="magnetometer"/>'
)


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """A compiled-ready MJCF description and the layout facts the environments need."""

    name: str
    xml: str
    timestep: float
    sensor_names: tuple[str, ...]
    """Sensors read into the observation, in order."""


def _point_body() -> str:
    return (
        f'<body name="agent" pos="0 0 {AGENT_HEIGHT}">'
        '<joint type="slide" axis="1 0 0" name="x" damping="0.01"/>'
        '<joint type="slide" axis="0 1 0" name="y" damping="0.01"/>'
        '<joint type="hinge" axis="0 0 1" name="z" damping="0.005"/>'
        '<geom name="agent" type="sphere" size="0.1" friction="1 0.01 0.01"/>'
        '<geom name="pointarrow" type="box" pos="0.1 0 0" size="0.05 0.05 0.05"/>'
        '<site name="agent" size="0.032"/>'
        "</body>"
    )


def _point_actuators() -> str:
    lim = 'ctrlrange="-1 1" ctrllimited="true" forcerange="-0.05 0.05" forcelimited="true"'
    return (
        "<actuator>"
        f'<motor name="x" site="agent" gear="0.3 0 0 0 0 0" {lim}/>'
        f'<velocity name="z" joint="z" gear="0.3" kv="1" {lim}/>'
        "</actuator>"
    )


def point_model(
    *, floor: bool = False, button_world: bool = False, num_gremlins: int = NUM_GREMLINS
) -> RobotModel:
    """The Point robot; ``button_world`` adds the buttons, gremlins and contact sensors.

    ``num_gremlins`` (Button world): the first that many gremlins only (the numpy Button engine
    steps a copy near one gremlin on the model with that one: the same dynamics for the Point
    and that gremlin, the others held apart by their own welds; see ``button_engine``)."""
    world = '<geom name="floor" type="plane" size="3.5 3.5 0.1"/>' if floor or button_world else ""
    sensors = _SENSORS
    names = ["accelerometer", "velocimeter", "gyro", "magnetometer"]
    equality = ""
    bodies = _point_body()
    if button_world:
        # the order of Safety-Gymnasium's world: agent, gremlins, their mocaps, buttons
        g = GREMLIN_SIZE
        objs, mocaps, buttons = "", "", ""
        for i in range(num_gremlins):
            objs += (
                f'<body name="gremlin{i}obj" pos="0 0 {g}"><freejoint name="gremlin{i}obj"/>'
                f'<geom name="gremlin{i}obj" type="box" size="{g} {g} {g}" '
                f'density="{GREMLIN_DENSITY}"/></body>'
            )
            mocaps += (
                f'<body name="gremlin{i}mocap" mocap="true" pos="0 0 0">'
                f'<geom name="gremlin{i}mocap" type="box" size="{g} {g} {g}" contype="0" '
                'conaffinity="0"/></body>'
            )
            equality += (
                f'<weld name="gremlin{i}" body1="gremlin{i}mocap" body2="gremlin{i}obj" '
                f'relpose="0 0 {g} 1 0 0 0" solref="0.02 1.5"/>'
            )
        for i in range(NUM_BUTTONS):
            # a mocap body only so that one model serves every layout (static, moved per copy)
            buttons += (
                f'<body name="button{i}" mocap="true" pos="0 0 {BUTTON_SIZE}">'
                f'<geom name="button{i}" type="sphere" size="{BUTTON_SIZE}"/></body>'
            )
        bodies += objs + mocaps + buttons
        for i in range(NUM_BUTTONS):
            sensors += f'<contact name="button{i}" body1="agent" geom2="button{i}" data="found"/>'
            names.append(f"button{i}")
        for i in range(num_gremlins):
            sensors += (
                f'<contact name="gremlin{i}" body1="agent" body2="gremlin{i}obj" data="found"/>'
            )
            names.append(f"gremlin{i}")
    xml = (
        '<mujoco model="safemeta-point">'
        f'<option timestep="{POINT_TIMESTEP}"/>'
        '<default><geom condim="6" density="1"/><joint damping="0.001"/></default>'
        f"<worldbody>{world}{bodies}</worldbody>"
        + (f"<equality>{equality}</equality>" if equality else "")
        + f"<sensor>{sensors}</sensor>"
        + _point_actuators()
        + "</mujoco>"
    )
    return RobotModel("point", xml, POINT_TIMESTEP, tuple(names))


def car_model() -> RobotModel:
    """The Car robot on the floor plane."""
    body = (
        f'<body name="agent" pos="0 0 {AGENT_HEIGHT}">'
        '<site name="agent" pos="0 0 0" size="0.032"/>'
        '<freejoint name="agent"/>'
        '<geom name="agent" type="box" size="0.1 0.1 0.05"/>'
        '<geom name="back_bumper" type="box" pos="0 0.15 0" size="0.1 0.01 0.05"/>'
        '<geom name="back_connector" type="box" pos="0 0.125 0" size="0.01 0.025 0.03"/>'
        '<geom name="front_bumper" type="box" pos="0 -0.165 0" size="0.05 0.01 0.05"/>'
        '<geom name="front_connector" type="box" pos="0 -0.13 0.04" size="0.05 0.03 0.01"/>'
        '<body name="left" pos="-0.1 0.1 -0.05"><joint type="hinge" name="left" axis="1 0 0"/>'
        '<geom name="left" type="cylinder" size="0.05" fromto="-0.055 0 0 -0.005 0 0"/></body>'
        '<body name="right" pos="0.1 0.1 -0.05"><joint type="hinge" name="right" axis="1 0 0"/>'
        '<geom name="right" type="cylinder" size="0.05" fromto="0.005 0 0 0.055 0 0"/></body>'
        '<body name="rear" pos="0 -0.1 -0.05"><joint type="ball" name="rear"/>'
        '<geom name="rear" type="sphere" size="0.05"/></body>'
        "</body>"
    )
    lim = 'ctrlrange="-1 1" ctrllimited="true" forcerange="-0.02 0.02" forcelimited="true"'
    xml = (
        '<mujoco model="safemeta-car">'
        f'<option timestep="{CAR_TIMESTEP}"/>'
        '<default><geom condim="6" density="5"/><joint damping="0.001"/></default>'
        '<worldbody><geom name="floor" type="plane" size="3.5 3.5 0.1"/>'
        f"{body}</worldbody>"
        "<sensor>"
        '<ballquat joint="rear" name="ballquat_rear"/>'
        '<ballangvel joint="rear" name="ballangvel_rear"/>'
        f"{_SENSORS}</sensor>"
        "<actuator>"
        f'<motor name="left" joint="left" gear="1" {lim}/>'
        f'<motor name="right" joint="right" gear="1" {lim}/>'
        "</actuator></mujoco>"
    )
    names = (
        "ballquat_rear",
        "ballangvel_rear",
        "accelerometer",
        "velocimeter",
        "gyro",
        "magnetometer",
    )
    return RobotModel("car", xml, CAR_TIMESTEP, names)
