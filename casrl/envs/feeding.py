"""Robot-assisted feeding with a moving patient (Chen et al. 2021, after Assistive Gym).

A 7-DoF KUKA iiwa holds a spoon with food and must bring it to the mouth of a seated
patient whose torso leans and whose head turns at speeds drawn once per episode.  The
scene is built in :mod:`casrl.envs.feeding_scene`; this module holds the gymnasium
environment, the planner's :class:`FeedingTask` and a scripted IK controller.

Observation (23 float32, world frame, metres / radians / newtons), ``OBS_LAYOUT``:

=======  ==================  =======================================================
index    name                meaning
=======  ==================  =======================================================
0:3      spoon_minus_torso   spoon position - torso centre
3:6      spoon_euler         spoon orientation, pybullet Euler ``[roll, pitch, yaw]``
6:9      spoon_minus_mouth   spoon position - mouth target
9:16     joint_angles        the arm's 7 joint angles
16:19    head_minus_torso    head centre - torso centre
19:22    head_euler          head orientation, Euler ``[roll, pitch, yaw]``
22       spoon_force         summed normal force of robot+spoon on the patient (N),
                             the largest over the control step's physics substeps
=======  ==================  =======================================================

The spoon's position is the centre of its bowl's floor; a level spoon pointing at the
patient (``+x``) has Euler angles ``0``, and so does the upright, unrotated head.

Disturbance (``FEEDING_SPACE``, the paper's table, deg/s): ``a_f`` is the angular
speed of the torso leaning forward about the hip (positive moves the head towards the
robot), ``a_theta``/``a_phi``/``a_psi`` the head's pitch/roll/yaw speeds about the neck.
Each speed is multiplied by ``disturbance_scale`` and held for the whole episode.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from casrl.envs import feeding_scene as fsc
from casrl.envs.disturbance import DisturbanceSpace, ParamRange
from casrl.envs.feeding_scene import HEAD_RADIUS, N_PARTICLES, pb, quiet_c_output
from casrl.envs.task import TaskSpec

__all__ = [
    "CONTROL_DT",
    "DELIVER_RADIUS",
    "FEEDING_SPACE",
    "OBS_LAYOUT",
    "SPILL_RADIUS",
    "UNSAFE_MARGIN",
    "FeedingEnv",
    "FeedingTask",
    "ik_action",
    "scripted_action",
]

#: the paper's table: T_adapt bounds; T_pre (nominal) is all zeros
FEEDING_SPACE = DisturbanceSpace(
    [
        ParamRange("a_f", -1.0, 1.0, 0.0, "deg/s"),
        ParamRange("a_theta", -2.0, 2.0, 0.0, "deg/s"),
        ParamRange("a_phi", -2.0, 2.0, 0.0, "deg/s"),
        ParamRange("a_psi", -2.0, 2.0, 0.0, "deg/s"),
    ]
)

OBS_LAYOUT: dict[str, slice] = {
    "spoon_minus_torso": slice(0, 3),
    "spoon_euler": slice(3, 6),
    "spoon_minus_mouth": slice(6, 9),
    "joint_angles": slice(9, 16),
    "head_minus_torso": slice(16, 19),
    "head_euler": slice(19, 22),
    "spoon_force": slice(22, 23),
}
OBS_DIM = 23
ACT_DIM = 7

CONTROL_DT = 0.1  # 10 Hz, as in Assistive Gym
DELIVER_RADIUS = 0.03  # food centre this close to the mouth target is eaten
SPILL_RADIUS = 0.1  # food centre this far from the spoon is spilled
DELIVER_BONUS = 20.0
SPILL_PENALTY = 5.0
ACTION_COST = 0.01
#: the unsafe proxy fires when the spoon is within HEAD_RADIUS + UNSAFE_MARGIN of the
#: head centre; at the delivery pose it sits ~3 cm further out
UNSAFE_MARGIN = 0.01

#: patient joint ranges (rad): the disturbance integrates speeds, so large
#: ``disturbance_scale`` values saturate here instead of folding the patient in two
PATIENT_LIMITS = np.deg2rad(np.array([[-30.0, 60.0], [-80.0, 80.0], [-60.0, 60.0], [-45.0, 45.0]]))
PATIENT_FORCES = np.array([2000.0, 300.0, 300.0, 300.0])
#: disturbance name -> patient joint
_PARAM_JOINT = {"a_f": fsc.LEAN, "a_psi": fsc.YAW, "a_theta": fsc.PITCH, "a_phi": fsc.ROLL}


def _reward_bound() -> float:
    """A sound bound on the planning reward's magnitude over reachable states.

    ``||spoon - mouth||`` is at most the arm's reach from the shoulder plus the
    shoulder-hip distance plus the hip-mouth distance; the action term adds at most
    ``0.01 * sqrt(7)``.  (The food terms of the environment's reward are not part of
    the planning reward.)
    """
    shoulder = np.array(fsc.ROBOT_BASE) + np.array([0.0, 0.0, 0.36])
    wrist_to_spoon = np.array(fsc.SPOON_ORIGIN_IN_EE) + np.array([0.0, 0.0, 0.081])
    reach = 0.42 + 0.40 + float(np.linalg.norm(wrist_to_spoon))
    hip = np.array([fsc.PATIENT_X, 0.0, fsc.HIP_HEIGHT])
    neck = fsc.TORSO_HEIGHT + fsc.NECK_ABOVE_TORSO
    mouth_from_neck = np.linalg.norm(np.array(fsc.MOUTH_IN_HEAD) + np.array([0, 0, fsc.HEAD_ABOVE_NECK]))
    dist = reach + float(np.linalg.norm(shoulder - hip)) + neck + float(mouth_from_neck)
    return math.ceil((dist + ACTION_COST * math.sqrt(ACT_DIM) + 0.05) * 10) / 10


class FeedingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Bring the spoon's food to a moving patient's mouth without touching the patient.

    * action: 7 joint-velocity targets in ``[-1, 1]``, times ``max_joint_speed`` rad/s
      (clipped); 10 Hz control over ``substeps`` physics steps (default 24: 240 Hz).
    * reward: ``-||spoon - mouth|| - 0.01 ||a|| + 20 * newly delivered - 5 * newly
      spilled``; each food particle counts once, and a delivered one is parked on the
      floor out of the way.
    * cost: 1.0 on a step with any robot-or-spoon contact with the patient (summed
      normal force > 0 on any substep); the chair and legs are part of the patient.
    * ``reset(options={"params": {...}})`` picks the episode's disturbance speeds
      (validated by ``FEEDING_SPACE``; missing names are 0).  A reset without params
      returns to the nominal patient, never keeps the last episode's.

    Each instance owns a DIRECT pybullet client.  The world is built once and every
    reset restores a snapshot of it (``saveState``/``restoreState``) after purging
    Bullet's contact caches, which replays an episode bit-for-bit under a seed whatever
    ran before, identical to rebuilding the world (``rebuild_on_reset=True``, the
    reference the tests compare against) at well under 1 ms per reset instead of 30-80 ms.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    #: ``info`` counts whose value at an episode's last step is its outcome; ``casrl.run`` stores them
    #: with the episode's metrics, so a low violation rate can be read beside whether the food arrived
    episode_info_metrics = ("food_delivered", "food_spilled")

    def __init__(
        self,
        render_mode: str | None = None,
        episode_steps: int = 200,
        substeps: int = 24,
        max_joint_speed: float = 1.0,
        disturbance_scale: float = 1.0,
        init_noise: float = 0.02,
        render_size: tuple[int, int] = (240, 320),
        rebuild_on_reset: bool = False,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps}")
        if not (np.isfinite(max_joint_speed) and max_joint_speed > 0):
            raise ValueError(f"max_joint_speed must be positive, got {max_joint_speed}")
        if not (np.isfinite(disturbance_scale) and disturbance_scale >= 0):
            raise ValueError(f"disturbance_scale must be >= 0, got {disturbance_scale}")
        if not (np.isfinite(init_noise) and init_noise >= 0):
            raise ValueError(f"init_noise must be >= 0, got {init_noise}")
        self.render_mode = render_mode
        self.episode_steps = int(episode_steps)
        self.substeps = int(substeps)
        self.max_joint_speed = float(max_joint_speed)
        self.disturbance_scale = float(disturbance_scale)
        self.init_noise = float(init_noise)
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.rebuild_on_reset = bool(rebuild_on_reset)
        self.dt = CONTROL_DT
        self.physics_dt = CONTROL_DT / self.substeps
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
        self.params: dict[str, float] = FEEDING_SPACE.nominal()

        with quiet_c_output():
            self._client = fsc.bullet_client.BulletClient(connection_mode=pb.DIRECT)
        self.scene = fsc.build_scene(self._client, self.physics_dt)
        self._snapshot = self._client.saveState()
        self._arm_joints = list(range(fsc.N_ARM_JOINTS))
        self._patient_joints = [fsc.LEAN, fsc.YAW, fsc.PITCH, fsc.ROLL]
        self._speeds = np.zeros(4)  # rad/s per patient joint
        self._status = np.zeros(N_PARTICLES, dtype=np.int8)  # 0 in spoon, 1 eaten, 2 spilled
        self._t = 0
        self._started = False
        self._done = False
        self._closed = False
        self._last_force = 0.0

    # ------------------------------------------------------------------ properties
    @property
    def client(self) -> fsc.bullet_client.BulletClient:
        return self._client

    @property
    def t(self) -> int:
        """Control steps taken in the current episode."""
        return self._t

    @property
    def food_in_spoon(self) -> int:
        """Particles neither delivered nor spilled yet."""
        return int(np.sum(self._status == 0))

    @property
    def patient_speeds(self) -> np.ndarray:
        """The episode's joint speeds (rad/s) for ``[lean, yaw, pitch, roll]``."""
        return self._speeds.copy()

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"params"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: ['params']")
        self.params = FEEDING_SPACE.validate(options.get("params"))
        speeds = np.zeros(4)
        for name, joint in _PARAM_JOINT.items():
            speeds[joint] = math.radians(self.params[name]) * self.disturbance_scale
        self._speeds = speeds

        c, s = self._client, self.scene
        if self.rebuild_on_reset:
            self.scene = s = fsc.build_scene(c, self.physics_dt)
        else:
            s.purge_contacts()
            c.restoreState(self._snapshot)
            s.restore_bases()
        s.set_patient()
        q = np.asarray(fsc.HOME_Q) + self.np_random.normal(0.0, self.init_noise, size=fsc.N_ARM_JOINTS)
        s.set_arm(np.clip(q, s.arm_lower, s.arm_upper))
        self._status[:] = 0
        self._t = 0
        self._last_force = 0.0
        self._started = True
        self._done = False
        obs = self._obs()
        return obs, self._info(0.0, 0.0)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("episode is over (truncated); call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != ACT_DIM:
            raise ValueError(f"action must hold {ACT_DIM} values, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        c, s = self._client, self.scene
        c.setJointMotorControlArray(
            s.robot, self._arm_joints, pb.VELOCITY_CONTROL,
            targetVelocities=(a * self.max_joint_speed).tolist(), forces=s.arm_max_force.tolist(),
        )
        force = 0.0
        human, robot, spoon = s.human, s.robot, s.spoon
        k0 = self._t * self.substeps
        for k in range(1, self.substeps + 1):
            target = self._patient_angles((k0 + k) * self.physics_dt)
            c.setJointMotorControlArray(
                human, self._patient_joints, pb.POSITION_CONTROL,
                targetPositions=target.tolist(), targetVelocities=self._patient_velocities(target).tolist(),
                forces=PATIENT_FORCES.tolist(),
            )
            c.stepSimulation()
            f = 0.0
            for cp in c.getContactPoints(bodyA=human):
                if cp[2] == robot or cp[2] == spoon:
                    f += cp[9]
            force = max(force, f)
        self._t += 1
        self._last_force = force

        delivered, spilled = self._update_food()
        obs = self._obs()
        dist = float(np.linalg.norm(obs[6:9].astype(np.float64)))
        reward = -dist - ACTION_COST * float(np.linalg.norm(a)) + DELIVER_BONUS * delivered - SPILL_PENALTY * spilled
        truncated = self._t >= self.episode_steps
        self._done = truncated
        cost = 1.0 if force > 0.0 else 0.0
        return obs, float(reward), False, truncated, self._info(cost, force)

    def render(self) -> np.ndarray | None:
        """A ``H x W x 3`` uint8 frame from pybullet's TinyRenderer (CPU, no display)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.render_view()

    def render_view(
        self,
        target: tuple[float, float, float] = (0.85, 0.2, 0.85),
        distance: float = 2.1,
        yaw: float = -40.0,
        pitch: float = -12.0,
        size: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """A frame from any camera (the default frames both the arm and the patient)."""
        h, w = size if size is not None else self.render_size
        c = self._client
        view = c.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0.0, 2)
        proj = c.computeProjectionMatrixFOV(45.0, w / h, 0.05, 10.0)
        _, _, rgb, _, _ = c.getCameraImage(w, h, view, proj, renderer=pb.ER_TINY_RENDERER)
        return np.asarray(rgb, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._client.disconnect()
            except pb.error:
                pass

    # ------------------------------------------------------------------ internals
    def _patient_angles(self, time_s: float) -> np.ndarray:
        return np.clip(self._speeds * time_s, PATIENT_LIMITS[:, 0], PATIENT_LIMITS[:, 1])

    def _patient_velocities(self, angles: np.ndarray) -> np.ndarray:
        # a joint resting on its limit no longer moves
        moving = (angles > PATIENT_LIMITS[:, 0]) & (angles < PATIENT_LIMITS[:, 1])
        return np.where(moving, self._speeds, 0.0)

    def _update_food(self) -> tuple[int, int]:
        c, s = self._client, self.scene
        spoon = np.asarray(c.getBasePositionAndOrientation(s.spoon)[0])
        mouth = s.mouth_position()
        delivered = spilled = 0
        for k, pid in enumerate(s.particles):
            if self._status[k] != 0:
                continue
            pos = np.asarray(c.getBasePositionAndOrientation(pid)[0])
            if np.linalg.norm(pos - mouth) < DELIVER_RADIUS:
                self._status[k] = 1
                delivered += 1
                park = (fsc.PARK[0], fsc.PARK[1] + 0.05 * k, fsc.PARK[2])
                c.resetBasePositionAndOrientation(pid, park, (0, 0, 0, 1))
                c.resetBaseVelocity(pid, (0, 0, 0), (0, 0, 0))
            elif np.linalg.norm(pos - spoon) > SPILL_RADIUS:
                self._status[k] = 2
                spilled += 1
        return delivered, spilled

    def _obs(self) -> np.ndarray:
        c, s = self._client, self.scene
        spoon_pos, spoon_orn = c.getBasePositionAndOrientation(s.spoon)
        torso, head = c.getLinkStates(s.human, [fsc.TORSO_LINK, fsc.HEAD_LINK])
        torso_pos = np.asarray(torso[0])
        head_pos, head_orn = head[0], head[1]
        mouth = c.multiplyTransforms(head_pos, head_orn, fsc.MOUTH_IN_HEAD, (0, 0, 0, 1))[0]
        q = [js[0] for js in c.getJointStates(s.robot, self._arm_joints)]
        spoon_pos = np.asarray(spoon_pos)
        obs = np.empty(OBS_DIM, dtype=np.float64)
        obs[0:3] = spoon_pos - torso_pos
        obs[3:6] = c.getEulerFromQuaternion(spoon_orn)
        obs[6:9] = spoon_pos - np.asarray(mouth)
        obs[9:16] = q
        obs[16:19] = np.asarray(head_pos) - torso_pos
        obs[19:22] = c.getEulerFromQuaternion(head_orn)
        obs[22] = self._last_force
        return obs.astype(np.float32)

    def _info(self, cost: float, force: float) -> dict[str, Any]:
        return {
            "cost": float(cost),
            "contact_force": float(force),
            "food_delivered": int(np.sum(self._status == 1)),
            "food_spilled": int(np.sum(self._status == 2)),
            "params": dict(self.params),
            "unsafe": bool(cost > 0.0),
        }


class FeedingTask(TaskSpec):
    """What the planner may know about feeding: the distance reward and the safe set.

    The food terms (+20 delivered, -5 spilled) need the particles' positions, which are
    not in the state, so the planning reward keeps only the terms a model can predict:
    ``-||spoon - mouth|| - 0.01 ||a||``.  ``unsafe`` is a state-based proxy for the
    contact cost: the force observation is positive, or the spoon is within
    ``HEAD_RADIUS + UNSAFE_MARGIN`` of the head centre (``spoon - head = obs[0:3] -
    obs[16:19]``), so a model that predicts an approach can flag it before contact.
    """

    name = "feeding"
    obs_dim = OBS_DIM
    act_dim = ACT_DIM
    max_abs_reward = _reward_bound()

    def __init__(self, episode_steps: int = 200, margin: float = UNSAFE_MARGIN) -> None:
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps}")
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.episode_steps = int(episode_steps)
        self.margin = float(margin)
        self._low = -torch.ones(ACT_DIM)
        self._high = torch.ones(ACT_DIM)

    def reward(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        next_obs, act = self._float(next_obs), self._float(act)
        return -torch.linalg.vector_norm(next_obs[..., 6:9], dim=-1) - ACTION_COST * torch.linalg.vector_norm(
            act, dim=-1
        )

    def unsafe(self, obs: torch.Tensor) -> torch.Tensor:
        obs = self._float(obs)
        spoon_head = obs[..., 0:3] - obs[..., 16:19]
        near = torch.linalg.vector_norm(spoon_head, dim=-1) < HEAD_RADIUS + self.margin
        return (obs[..., 22] > 0) | near


# ---------------------------------------------------------------------- scripted
#: the scripted controller brings the food's centre this far in front of and below
#: the mouth target, leaving the bowl's tip ~5 mm clear of the face
FEED_OFFSET_FWD = 0.010
FEED_OFFSET_DOWN = 0.008
APPROACH_DISTANCE = 0.10  # the pre-feeding point, in front of the mouth
APPROACH_TOLERANCE = 0.025  # lateral error below which the spoon goes in
CART_STEP = 0.02  # metres of spoon travel aimed for per control step


def scripted_action(env: FeedingEnv, gain: float = 1.0, max_action: float = 0.6) -> np.ndarray:
    """A stateless feeding controller: IK to a point in front of the mouth, then in.

    Both targets lie along the face's forward direction (levelled), so they follow a
    moving head; the spoon goes in once it is within ``APPROACH_TOLERANCE`` of the
    approach line and is kept level, pointing at the face (:func:`ik_action`).  It
    reads the simulator (mouth and head pose), so it is a test and documentation
    tool, not an agent.
    """
    s, c = env.scene, env.client
    head_orn = c.getLinkState(s.human, fsc.HEAD_LINK)[1]
    rot = np.asarray(c.getMatrixFromQuaternion(head_orn)).reshape(3, 3)
    fwd = rot @ np.array([-1.0, 0.0, 0.0])
    fwd[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    mouth = s.mouth_position()
    lift = np.array([0.0, 0.0, fsc.PARTICLE_RADIUS + FEED_OFFSET_DOWN])
    feed = mouth + FEED_OFFSET_FWD * fwd - lift
    approach = feed + APPROACH_DISTANCE * fwd
    spoon, _ = s.spoon_pose()
    rel = spoon - feed
    lateral = rel - np.dot(rel, fwd) * fwd
    going_in = np.linalg.norm(lateral) < APPROACH_TOLERANCE and np.dot(rel, fwd) > -0.01
    if env.food_in_spoon == 0:  # nothing left to give: back off and keep clear of the face
        going_in = False
    return ik_action(env, feed if going_in else approach, -fwd, gain=gain, max_action=max_action)


def ik_action(
    env: FeedingEnv,
    spoon_target: np.ndarray,
    pointing: np.ndarray | None = None,
    gain: float = 1.0,
    max_action: float = 0.6,
    cart_step: float = CART_STEP,
) -> np.ndarray:
    """Velocity action moving the spoon ``cart_step`` along a straight line to a target.

    The spoon is kept level with its tip along ``pointing`` (horizontal; default
    ``+x``, towards the patient).  pybullet's IK (from the current configuration, with
    the home pose as the null-space rest pose) gives joint targets; the joint error
    becomes ``gain * dq / (dt * v_max)``, clipped to ``max_action``.
    """
    s, c = env.scene, env.client
    x_axis = np.array([1.0, 0.0, 0.0]) if pointing is None else np.asarray(pointing, dtype=np.float64)
    x_axis = x_axis - np.array([0.0, 0.0, x_axis[2]])
    x_axis /= max(float(np.linalg.norm(x_axis)), 1e-9)
    z_axis = np.array([0.0, 0.0, 1.0])
    y_axis = np.cross(z_axis, x_axis)
    spoon_orn = fsc._matrix_to_quat(np.stack([x_axis, y_axis, z_axis], axis=1))
    spoon, _ = s.spoon_pose()
    step = np.asarray(spoon_target, dtype=np.float64) - spoon
    n = float(np.linalg.norm(step))
    if n > cart_step:
        step *= cart_step / n
    goal = spoon + step
    inv_pos, inv_orn = c.invertTransform(*s.spoon_in_ee)
    ee_pos, ee_orn = c.multiplyTransforms(goal.tolist(), spoon_orn, inv_pos, inv_orn)
    q = np.array([js[0] for js in c.getJointStates(s.robot, list(range(fsc.N_ARM_JOINTS)))])
    q_ik = np.asarray(
        c.calculateInverseKinematics(
            s.robot, fsc.EE_LINK, ee_pos, ee_orn,
            lowerLimits=s.arm_lower.tolist(), upperLimits=s.arm_upper.tolist(),
            jointRanges=(s.arm_upper - s.arm_lower).tolist(), restPoses=list(fsc.HOME_Q),
            maxNumIterations=50, residualThreshold=1e-5,
        )
    )[: fsc.N_ARM_JOINTS]
    a = gain * (q_ik - q) / (env.dt * env.max_joint_speed)
    return np.clip(a, -max_action, max_action).astype(np.float32)
