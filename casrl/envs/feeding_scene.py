"""The feeding scene: a KUKA iiwa holding a spoon in front of a seated patient.

Everything except the arm is built from primitives so the scene needs nothing beyond
``pybullet_data``.  World frame: ``z`` up; the patient sits at ``x = PATIENT_X, y = 0``
facing ``-x``, so the head's neutral orientation is the identity and its Euler angles
stay away from the +-pi wrap.  The arm stands on a pedestal in front of the patient and
to their right (``ROBOT_BASE``), so bringing the spoon from its home pose to the mouth
is a sideways sweep at mid-reach rather than a stretch along the arm's radius: the
scripted controller still feeds a patient held leaning -20 to +30 degrees (``T_adapt``
reaches +-20 degrees after 20 s), where an arm facing the patient head-on ran out of
reach or of elbow range.

The patient is ONE multibody so that one ``getContactPoints(bodyA=human)`` call sees
every body part:

=====  ==================  ==========================================================
link   joint (axis)        meaning
=====  ==================  ==========================================================
base   fixed               chair seat, backrest and thighs (static)
0      hip, revolute -y    torso lean; positive = forward, the head moves towards -x
1      neck, revolute +z   head yaw ``psi``
2      neck, revolute +y   head pitch ``theta`` (positive tilts the face up)
3      neck, revolute +x   head roll ``phi``; this link is the head (a sphere)
=====  ==================  ==========================================================

The neck joints are chained yaw -> pitch -> roll so that, with the torso upright, the
head's world Euler angles (pybullet's ``[roll, pitch, yaw]``) equal the joint angles
``[phi, theta, psi]`` exactly.

The spoon is a separate base-only multibody welded to the arm's last link with a
fixed constraint (as Assistive Gym does); its frame has ``x`` along the handle towards
the tip, ``z`` out of the bowl, and its origin on the top of the bowl's floor, where
food rests.  "The spoon's position" everywhere in this package means that origin.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np


try:
    _LIBC: ctypes.CDLL | None = ctypes.CDLL(None)
except OSError:  # no C library handle on this platform: nothing buffered to flush
    _LIBC = None


def _c_fflush() -> None:
    if _LIBC is not None:
        try:
            _LIBC.fflush(None)
        except (AttributeError, OSError):
            pass


@contextmanager
def quiet_c_output() -> Iterator[None]:
    """Silence C-level prints (pybullet's banner, ``argv[0]=``, ``b3Warning``) on fd 1 and 2.

    pybullet writes with ``printf`` from C, below ``sys.stdout``, so only swapping the
    file descriptors themselves keeps a training log (or a test's captured output)
    clean.  Use it only around pybullet calls known to chatter (import, connect,
    ``loadURDF``): anything else printed meanwhile, errors included, is lost too.
    """
    streams = (sys.stdout, sys.stderr)
    for st in streams:
        try:
            st.flush()
        except (AttributeError, OSError, ValueError):
            pass
    _c_fflush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    saved = [os.dup(fd) for fd in (1, 2)]
    try:
        for fd in (1, 2):
            os.dup2(devnull, fd)
        yield
    finally:
        _c_fflush()  # C stdio buffers what it printed: drop that into the null device now
        for fd, keep in zip((1, 2), saved):
            os.dup2(keep, fd)
            os.close(keep)
        os.close(devnull)


with quiet_c_output():  # pybullet prints its build banner on import
    import pybullet as pb  # noqa: E402
    import pybullet_data  # noqa: E402
    from pybullet_utils import bullet_client  # noqa: E402

__all__ = [
    "HEAD_RADIUS",
    "HOME_Q",
    "MOUTH_IN_HEAD",
    "N_PARTICLES",
    "PARTICLE_RADIUS",
    "PATIENT_X",
    "Scene",
    "build_scene",
    "quiet_c_output",
]

#: constraint-solver iterations per physics step (pybullet's default is 50).  Food
#: resting in the spoon makes most of the solver's work; 20 iterations cut a physics
#: step from ~112 us to ~68 us of CPU with the same weld error (2.9 mm worst case under
#: full-speed random actions), head tracking (0.01 deg) and scripted-feeding outcome.
SOLVER_ITERATIONS = 20

# ---------------------------------------------------------------- geometry (metres)
ROBOT_BASE = (0.695, 0.45, 0.70)  # at the patient's right, in front, on a 0.7 m pedestal
PATIENT_X = 1.12  # chair centre; the patient faces -x
SEAT_TOP = 0.47
HIP_HEIGHT = 0.50  # the lean joint, just above the seat
TORSO_HEIGHT = 0.50
TORSO_HALF = (0.10, 0.17, TORSO_HEIGHT / 2)
NECK_ABOVE_TORSO = 0.04  # the three neck joints share one pivot
HEAD_ABOVE_NECK = 0.12  # head centre above the neck pivot
HEAD_RADIUS = 0.10
#: the mouth target in the head link's frame (relative to the head centre): on the
#: face's centre line, 3 cm below the centre and 2.9 cm in front of the skin, where the
#: lips take food off a spoon (Assistive Gym's ``target``).  Food within 3 cm of it
#: counts as delivered, so the spoon can deliver without touching the face.
MOUTH_IN_HEAD = (-0.125, 0.0, -0.03)

# patient joint indices
LEAN, YAW, PITCH, ROLL = 0, 1, 2, 3
HEAD_LINK = 3
TORSO_LINK = 0

# arm
EE_LINK = 6
N_ARM_JOINTS = 7
#: the spoon is held like a gripper holds it: the handle's end is pressed to the
#: flange (4.5 cm beyond the last link's frame) and the handle runs perpendicular to
#: the last link, so with the flange pointing down the spoon is level and the last
#: joint sets its heading.
SPOON_ORIGIN_IN_EE = (0.154, 0.0, 0.051)
#: spoon axes (columns) in the EE frame: x_spoon = x_ee, y_spoon = -y_ee, z_spoon = -z_ee
SPOON_ROT_IN_EE = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
SPOON_MASS = 0.05
BOWL_HALF = (0.03, 0.025)  # inner half length (x) and half width (y) of the bowl floor
RIM_HEIGHT = 0.012  # above the floor: higher than a particle's radius, so food cannot roll out
WALL = 0.002  # half thickness of floor and rims
HANDLE_LENGTH = 0.12

# food
N_PARTICLES = 4
PARTICLE_RADIUS = 0.01
PARTICLE_MASS = 0.002
#: resting positions in the spoon frame: a 2 x 2 grid on the floor of the bowl
PARTICLE_IN_SPOON = tuple(
    (dx, dy, PARTICLE_RADIUS) for dx in (-0.011, 0.011) for dy in (-0.011, 0.011)
)
#: a far corner of the floor where delivered food is parked (static, out of the way)
PARK = (-1.0, -1.5, PARTICLE_RADIUS)

#: the arm's home configuration: spoon level, pointing at the face (+x), 0.295 m in
#: front of and 1 cm below the mouth target, elbow up, every joint >= 0.3 rad from its
#: limits; solved once offline by least squares on the forward kinematics
HOME_Q = (0.634, -0.413, 0.768, 1.791, -0.324, -1.068, -1.623)

_SKIN = (0.93, 0.76, 0.62, 1.0)
_SHIRT = (0.25, 0.45, 0.75, 1.0)
_TROUSERS = (0.25, 0.25, 0.35, 1.0)
_CHAIR = (0.35, 0.35, 0.38, 1.0)
_SPOON = (0.80, 0.80, 0.85, 1.0)
_FOOD = (0.95, 0.65, 0.10, 1.0)
_MOUTH = (0.85, 0.10, 0.15, 1.0)


@dataclass
class Scene:
    """Body ids of one built scene and the fixed transforms needed to read it."""

    client: bullet_client.BulletClient
    robot: int
    human: int
    spoon: int
    particles: list[int]
    constraint: int
    floor: int
    #: spoon frame relative to the EE link's URDF frame
    spoon_in_ee: tuple[tuple[float, float, float], tuple[float, float, float, float]]
    arm_lower: np.ndarray
    arm_upper: np.ndarray
    arm_max_force: np.ndarray
    #: the fixed bases' poses as pybullet reports them, for :meth:`restore_bases`
    base_poses: dict[int, tuple[tuple, tuple]]

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.client.getLinkState(self.robot, EE_LINK, computeForwardKinematics=True)
        return np.asarray(s[4]), np.asarray(s[5])

    def spoon_pose_from_ee(self) -> tuple[tuple, tuple]:
        """Where the spoon must be for the current arm configuration."""
        pos, orn = self.client.getLinkState(self.robot, EE_LINK, computeForwardKinematics=True)[4:6]
        return self.client.multiplyTransforms(pos, orn, *self.spoon_in_ee)

    def spoon_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, orn = self.client.getBasePositionAndOrientation(self.spoon)
        return np.asarray(pos), np.asarray(orn)

    def mouth_position(self) -> np.ndarray:
        s = self.client.getLinkState(self.human, HEAD_LINK, computeForwardKinematics=True)
        return np.asarray(self.client.multiplyTransforms(s[0], s[1], MOUTH_IN_HEAD, (0, 0, 0, 1))[0])

    def set_arm(self, q: Sequence[float]) -> None:
        """Teleport the arm (zero velocity), the spoon with it, and food into the bowl."""
        c = self.client
        for j in range(N_ARM_JOINTS):
            c.resetJointState(self.robot, j, float(q[j]), 0.0)
        pos, orn = self.spoon_pose_from_ee()
        c.resetBasePositionAndOrientation(self.spoon, pos, orn)
        c.resetBaseVelocity(self.spoon, (0, 0, 0), (0, 0, 0))
        for pid, local in zip(self.particles, PARTICLE_IN_SPOON):
            ppos, _ = c.multiplyTransforms(pos, orn, local, (0, 0, 0, 1))
            c.resetBasePositionAndOrientation(pid, ppos, (0, 0, 0, 1))
            c.resetBaseVelocity(pid, (0, 0, 0), (0, 0, 0))

    def purge_contacts(self) -> None:
        """Forget every cached contact, so an episode cannot inherit the last one's.

        ``restoreState`` puts poses and velocities back but leaves Bullet's persistent
        contact manifolds (and their warm-start impulses) from the previous episode in
        place, which made replays drift by ~1e-4 depending on history.  Pulling every
        movable body far apart and running collision detection destroys all pairs;
        call :meth:`restore_bases` after restoring the snapshot.
        """
        c = self.client
        for i, body in enumerate((self.robot, self.human, self.spoon, *self.particles)):
            c.resetBasePositionAndOrientation(body, (100.0 + 10.0 * i, 100.0, 100.0), (0, 0, 0, 1))
        c.performCollisionDetection()

    def restore_bases(self) -> None:
        """Put the fixed bases back (pybullet poses a base by its centre of mass)."""
        for body, (pos, orn) in self.base_poses.items():
            self.client.resetBasePositionAndOrientation(body, pos, orn)

    def set_patient(self, angles: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> None:
        for j, a in enumerate(angles):
            self.client.resetJointState(self.human, j, float(a), 0.0)


def _box(c, half, pos=(0.0, 0.0, 0.0), rgba=None):
    col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=half, collisionFramePosition=pos)
    vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=half, visualFramePosition=pos, rgbaColor=rgba)
    return col, vis


def _compound(c, parts: Sequence[tuple[tuple, tuple]], rgbas: Sequence[tuple] | None = None, collide=None):
    """One collision and one visual shape from several boxes ``(half, pos)``."""
    collide = collide if collide is not None else [True] * len(parts)
    col_parts = [(h, p) for (h, p), k in zip(parts, collide) if k]
    col = c.createCollisionShapeArray(
        shapeTypes=[pb.GEOM_BOX] * len(col_parts),
        halfExtents=[h for h, _ in col_parts],
        collisionFramePositions=[p for _, p in col_parts],
    )
    rgbas = rgbas if rgbas is not None else [(0.5, 0.5, 0.5, 1.0)] * len(parts)
    vis = c.createVisualShapeArray(
        shapeTypes=[pb.GEOM_BOX] * len(parts),
        halfExtents=[h for h, _ in parts],
        visualFramePositions=[p for _, p in parts],
        rgbaColors=list(rgbas),
    )
    return col, vis


def _build_patient(c) -> int:
    seat_h = SEAT_TOP / 2
    chair = [
        ((0.22, 0.22, seat_h), (0.0, 0.0, seat_h)),  # seat block
        ((0.03, 0.22, 0.30), (0.25, 0.0, SEAT_TOP + 0.30)),  # backrest
        ((0.17, 0.08, 0.06), (-0.13, 0.09, SEAT_TOP + 0.06)),  # thighs
        ((0.17, 0.08, 0.06), (-0.13, -0.09, SEAT_TOP + 0.06)),
        ((0.05, 0.06, 0.25), (-0.33, 0.09, 0.25)),  # shins
        ((0.05, 0.06, 0.25), (-0.33, -0.09, 0.25)),
    ]
    base_col, base_vis = _compound(c, chair, [_CHAIR, _CHAIR, _TROUSERS, _TROUSERS, _TROUSERS, _TROUSERS])
    torso = [
        (TORSO_HALF, (0.0, 0.0, TORSO_HALF[2])),
        ((0.04, 0.04, 0.22), (-0.02, 0.21, 0.25)),  # arms hanging at the sides
        ((0.04, 0.04, 0.22), (-0.02, -0.21, 0.25)),
    ]
    torso_col, torso_vis = _compound(c, torso, [_SHIRT, _SHIRT, _SHIRT])
    neck_col = c.createCollisionShape(
        pb.GEOM_CYLINDER, radius=0.045, height=0.08, collisionFramePosition=(0, 0, 0.02)
    )
    neck_vis = c.createVisualShape(
        pb.GEOM_CYLINDER, radius=0.045, length=0.08, visualFramePosition=(0, 0, 0.02), rgbaColor=_SKIN
    )
    head_centre = (0.0, 0.0, HEAD_ABOVE_NECK)
    head_col = c.createCollisionShape(pb.GEOM_SPHERE, radius=HEAD_RADIUS, collisionFramePosition=head_centre)
    mouth = tuple(h + m for h, m in zip(head_centre, MOUTH_IN_HEAD))
    lips = (-0.092, 0.0, HEAD_ABOVE_NECK - 0.03)
    eyes = [(-0.085, s * 0.035, HEAD_ABOVE_NECK + 0.035) for s in (1, -1)]
    head_vis = c.createVisualShapeArray(
        shapeTypes=[pb.GEOM_SPHERE, pb.GEOM_BOX, pb.GEOM_SPHERE, pb.GEOM_SPHERE, pb.GEOM_SPHERE],
        radii=[HEAD_RADIUS, 0.0, 0.008, 0.012, 0.012],
        halfExtents=[(0, 0, 0), (0.012, 0.03, 0.008), (0, 0, 0), (0, 0, 0), (0, 0, 0)],
        visualFramePositions=[head_centre, lips, mouth, eyes[0], eyes[1]],
        rgbaColors=[_SKIN, _MOUTH, _MOUTH, (0.1, 0.1, 0.1, 1), (0.1, 0.1, 0.1, 1)],
    )
    tiny = (0.0, 0.0, 0.0, 1.0)
    neck_z = TORSO_HEIGHT + NECK_ABOVE_TORSO
    return c.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=base_col,
        baseVisualShapeIndex=base_vis,
        basePosition=(PATIENT_X, 0.0, 0.0),
        linkMasses=[25.0, 0.2, 0.2, 4.0],
        linkCollisionShapeIndices=[torso_col, neck_col, -1, head_col],
        linkVisualShapeIndices=[torso_vis, neck_vis, -1, head_vis],
        linkPositions=[(0.0, 0.0, HIP_HEIGHT), (0.0, 0.0, neck_z), (0, 0, 0), (0, 0, 0)],
        linkOrientations=[tiny] * 4,
        linkInertialFramePositions=[(0.0, 0.0, TORSO_HALF[2]), (0, 0, 0), (0, 0, 0), head_centre],
        linkInertialFrameOrientations=[tiny] * 4,
        linkParentIndices=[0, 1, 2, 3],
        linkJointTypes=[pb.JOINT_REVOLUTE] * 4,
        linkJointAxis=[(0, -1, 0), (0, 0, 1), (0, 1, 0), (1, 0, 0)],
    )


def _build_spoon(c) -> int:
    bx, by = BOWL_HALF
    rim_z = RIM_HEIGHT / 2
    parts = [
        ((bx + 2 * WALL, by + 2 * WALL, WALL), (0.0, 0.0, -WALL)),  # floor
        ((WALL, by + 2 * WALL, rim_z), (bx + WALL, 0.0, rim_z)),  # tip rim
        ((WALL, by + 2 * WALL, rim_z), (-bx - WALL, 0.0, rim_z)),  # back rim
        ((bx, WALL, rim_z), (0.0, by + WALL, rim_z)),  # side rims
        ((bx, WALL, rim_z), (0.0, -by - WALL, rim_z)),
        ((HANDLE_LENGTH / 2, 0.007, 0.003), (-bx - 2 * WALL - HANDLE_LENGTH / 2, 0.0, 0.003)),
    ]
    col, vis = _compound(c, parts, [_SPOON] * len(parts))
    return c.createMultiBody(baseMass=SPOON_MASS, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis)


def build_scene(client: bullet_client.BulletClient, physics_dt: float) -> Scene:
    """Load and assemble everything into an empty world; the arm ends at ``HOME_Q``."""
    c = client
    c.resetSimulation()
    c.setGravity(0.0, 0.0, -9.81)
    c.setTimeStep(physics_dt)
    # sort broadphase pairs so the solver's order does not depend on the world's history
    c.setPhysicsEngineParameter(deterministicOverlappingPairs=1, numSolverIterations=SOLVER_ITERATIONS)
    c.setAdditionalSearchPath(pybullet_data.getDataPath())

    # a finite slab, not an infinite plane: a plane overlaps every body forever, which
    # would keep contact caches alive across resets (see ``Scene.purge_contacts``)
    floor_col, floor_vis = _box(c, (2.0, 2.0, 0.05), (0.0, 0.0, -0.05), (0.82, 0.80, 0.76, 1.0))
    floor = c.createMultiBody(0.0, floor_col, floor_vis, (0.5, 0.0, 0.0))
    ped_col, ped_vis = _box(c, (0.12, 0.12, ROBOT_BASE[2] / 2), (0, 0, ROBOT_BASE[2] / 2), (0.3, 0.3, 0.3, 1))
    c.createMultiBody(0.0, ped_col, ped_vis, (ROBOT_BASE[0], ROBOT_BASE[1], 0.0))

    with quiet_c_output():
        robot = c.loadURDF("kuka_iiwa/model.urdf", ROBOT_BASE, useFixedBase=True)
    human = _build_patient(c)
    spoon = _build_spoon(c)

    # the spoon is part of the robot: no collisions between them
    for j in range(-1, N_ARM_JOINTS):
        c.setCollisionFilterPair(robot, spoon, j, -1, 0)

    spoon_orn_in_ee = _matrix_to_quat(SPOON_ROT_IN_EE)
    spoon_in_ee = (SPOON_ORIGIN_IN_EE, spoon_orn_in_ee)
    # constraint frames are relative to the links' centre-of-mass frames
    com_pos, com_orn = c.getDynamicsInfo(robot, EE_LINK)[3:5]
    inv_pos, inv_orn = c.invertTransform(com_pos, com_orn)
    par_pos, par_orn = c.multiplyTransforms(inv_pos, inv_orn, *spoon_in_ee)
    constraint = c.createConstraint(
        robot, EE_LINK, spoon, -1, pb.JOINT_FIXED, (0, 0, 0),
        parentFramePosition=par_pos, childFramePosition=(0, 0, 0),
        parentFrameOrientation=par_orn, childFrameOrientation=(0, 0, 0, 1),
    )
    c.changeConstraint(constraint, maxForce=2000.0)

    sphere_col = c.createCollisionShape(pb.GEOM_SPHERE, radius=PARTICLE_RADIUS)
    sphere_vis = c.createVisualShape(pb.GEOM_SPHERE, radius=PARTICLE_RADIUS, rgbaColor=_FOOD)
    particles = []
    for k in range(N_PARTICLES):
        pid = c.createMultiBody(PARTICLE_MASS, sphere_col, sphere_vis, (PARK[0], PARK[1] + 0.05 * k, PARK[2]))
        c.changeDynamics(pid, -1, lateralFriction=0.8, rollingFriction=1e-4, spinningFriction=1e-4, restitution=0.0)
        particles.append(pid)
    c.changeDynamics(spoon, -1, lateralFriction=0.8, restitution=0.0)

    info = [c.getJointInfo(robot, j) for j in range(N_ARM_JOINTS)]
    scene = Scene(
        client=c, robot=robot, human=human, spoon=spoon, particles=particles, constraint=constraint,
        floor=floor, spoon_in_ee=spoon_in_ee,
        arm_lower=np.array([i[8] for i in info]), arm_upper=np.array([i[9] for i in info]),
        arm_max_force=np.array([i[10] for i in info]),
        base_poses={b: c.getBasePositionAndOrientation(b) for b in (robot, human)},
    )
    scene.set_patient()
    scene.set_arm(HOME_Q)
    return scene


def _matrix_to_quat(m: np.ndarray) -> tuple[float, float, float, float]:
    """``[x, y, z, w]`` of a proper rotation matrix (Shepperd's method, w-branch suffices here)."""
    m = np.asarray(m, dtype=np.float64)
    tr = np.trace(m)
    if tr > -0.99:
        w = np.sqrt(1.0 + tr) / 2
        x = (m[2, 1] - m[1, 2]) / (4 * w)
        y = (m[0, 2] - m[2, 0]) / (4 * w)
        z = (m[1, 0] - m[0, 1]) / (4 * w)
    else:  # rotation by ~pi: use the largest diagonal entry
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        v = np.zeros(3)
        v[i] = np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 0.0)) / 2
        w = (m[k, j] - m[j, k]) / (4 * v[i])
        v[j] = (m[j, i] + m[i, j]) / (4 * v[i])
        v[k] = (m[k, i] + m[i, k]) / (4 * v[i])
        x, y, z = v
    return (float(x), float(y), float(z), float(w))
