"""Minitaur quadruped that learns to walk forward, optionally carrying a duck or a ball.

A gymnasium rewrite of pybullet's old MinitaurBulletEnv (and estool's duck and ball
variants) with the same physics, DC-motor model, observation, action and reward, so
scores compare with estool's. The scene is loaded once; every reset restores the state
saved right after loading, so an episode depends only on its seed.
"""

import math

import gymnasium
import numpy as np
import pybullet
from gymnasium import spaces

from custom_envs.bullet_scene import check_render_mode, configure_physics, open_scene

NUM_MOTORS = 8
# Motor order of the observation and the action; each leg has an L and an R motor.
MOTOR_JOINT_NAMES = (
    "motor_front_leftL_joint", "motor_front_leftR_joint",
    "motor_back_leftL_joint", "motor_back_leftR_joint",
    "motor_front_rightL_joint", "motor_front_rightR_joint",
    "motor_back_rightL_joint", "motor_back_rightR_joint",
)
LEG_NAMES = ("front_left", "back_left", "front_right", "back_right")
# The left motors are mounted mirrored, so their angles are negated.
MOTOR_DIRECTIONS = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64)

BASE_START_POSITION = (0.0, 0.0, 0.2)
BASE_START_ORIENTATION = (0.0, 0.0, 0.0, 1.0)
MOTOR_START_ANGLE_RAD = math.pi / 2
KNEE_START_ANGLE_RAD = -2.1834
# The two lower legs of a leg meet at the foot: a point-to-point constraint closes the loop.
KNEE_PIVOT_ON_RIGHT_LINK = (0.0, 0.005, 0.2)
KNEE_PIVOT_ON_LEFT_LINK = (0.0, 0.01, 0.2)

# Physics of the old env with its accurate motor model: 0.01 s control step in 5 substeps.
CONTROL_STEP_S = 0.01
PHYSICS_SUBSTEPS = 5
PHYSICS_STEP_S = CONTROL_STEP_S / PHYSICS_SUBSTEPS
SOLVER_ITERATIONS = 300 // PHYSICS_SUBSTEPS
GRAVITY_MPS2 = -10.0
SETTLE_PHYSICS_STEPS = 100

# DC motor model (Ghost Robotics minitaur motors).
MOTOR_KP = 1.0
MOTOR_KD = 0.02
MOTOR_VOLTAGE_V = 16.0
MOTOR_RESISTANCE_OHM = 0.186
MOTOR_TORQUE_CONSTANT_NM_PER_A = 0.0954
MOTOR_VISCOUS_DAMPING_NMS = 0.0
NET_VOLTAGE_CLIP_V = 50.0  # diodes on the motor controller clip the net voltage
OBSERVED_TORQUE_LIMIT_NM = 5.7
MOTOR_SPEED_LIMIT_RAD_S = MOTOR_VOLTAGE_V / (MOTOR_VISCOUS_DAMPING_NMS + MOTOR_TORQUE_CONSTANT_NM_PER_A)
# Measured current-to-torque curve: torque saturates at high current.
CURRENT_TABLE_A = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
TORQUE_TABLE_NM = np.array([0.0, 1.0, 1.9, 2.45, 3.0, 3.25, 3.5])
# A motor that exceeds this torque for this long shuts down for the rest of the episode.
OVERHEAT_TORQUE_NM = 2.45
OVERHEAT_TIME_S = 1.0

# Physical properties drawn anew at every reset (the old env's default randomizer).
BASE_MASS_RELATIVE_RANGE = (-0.2, 0.2)
LEG_MASS_RELATIVE_RANGE = (-0.2, 0.2)
BATTERY_VOLTAGE_RANGE_V = (14.8, 16.8)
MOTOR_VISCOUS_DAMPING_RANGE_NMS = (0.0, 0.01)
FOOT_FRICTION_RANGE = (0.8, 1.5)

# A fallen robot: its up axis tilts past acos(0.85) or its base drops below 0.13 m.
FALLEN_UP_DOT_MIN = 0.85
FALLEN_BASE_HEIGHT_M = 0.13

DUCK_START_POSITION = (0.0, 0.0, 0.25)
DUCK_START_ORIENTATION = (0.5, 0.5, 0.5, 0.5)
# estool's ball: 2.5 cm, 0.5 kg, dropped onto the back; its huge inertia makes it slide, not roll.
BALL_START_POSITION = (0.1, 0.0, 0.7)
BALL_RADIUS_M = 0.025
BALL_MASS_KG = 0.5
BALL_INERTIA_DIAGONAL = (1.0, 1.0, 1.0)
BALL_ROLLING_FRICTION = 0.01
SMALL_SPHERE_URDF_RADIUS_M = 0.03  # radius of pybullet_data's sphere_small.urdf
PAYLOADS = (None, "duck", "ball")

CAMERA_DISTANCE_M = 1.0
CAMERA_YAW_DEG = 0.0
CAMERA_PITCH_DEG = -30.0
# Joint angles can pass pi (commands reach about 3.5 rad), so the bound leaves room.
ANGLE_OBSERVATION_BOUND_RAD = 2.0 * math.pi
OBSERVATION_MARGIN = 0.01


def leg_model_to_motor_angles(action):
    """Motor angles (rad) from the 8 leg-model actions in [-1, 1].

    action[0:4] extend each leg (spread its two motors apart), action[4:8] swing it.
    """
    action = np.asarray(action, dtype=np.float64)
    motor_index = np.arange(NUM_MOTORS)
    leg_index = motor_index // 2
    quarter_pi = math.pi / 4
    # The offset keeps the legs away from the straight-knee singularity.
    swing_rad = -quarter_pi * (action[NUM_MOTORS // 2 + leg_index] + 1.5)
    extension_rad = np.where(motor_index % 2 == 0, 1.0, -1.0) * quarter_pi * action[leg_index]
    extension_rad = np.where(motor_index >= NUM_MOTORS // 2, -extension_rad, extension_rad)
    return math.pi + swing_rad + extension_rad


def motor_torques(desired_angles, angles, velocities, battery_voltage_v, viscous_damping_nms):
    """(applied, observed) torques in N m of the DC motor model under PD position control."""
    pwm = np.clip(-MOTOR_KP * (angles - desired_angles) - MOTOR_KD * velocities, -1.0, 1.0)
    observed = np.clip(
        MOTOR_TORQUE_CONSTANT_NM_PER_A * pwm * battery_voltage_v / MOTOR_RESISTANCE_OHM,
        -OBSERVED_TORQUE_LIMIT_NM, OBSERVED_TORQUE_LIMIT_NM)
    back_emf_constant = MOTOR_TORQUE_CONSTANT_NM_PER_A + viscous_damping_nms
    net_voltage_v = np.clip(pwm * battery_voltage_v - back_emf_constant * velocities,
                            -NET_VOLTAGE_CLIP_V, NET_VOLTAGE_CLIP_V)
    current_a = net_voltage_v / MOTOR_RESISTANCE_OHM
    applied = np.sign(current_a) * np.interp(np.abs(current_a), CURRENT_TABLE_A, TORQUE_TABLE_NM)
    return applied, observed


class MinitaurEnv(gymnasium.Env):
    """Walk the minitaur forward (+x) for up to 1000 control steps of 0.01 s.

    Observation (28): motor angles (8, rad), motor velocities (8, rad/s), observed motor
    torques (8, N m), base orientation quaternion (4, x y z w).
    Action (8) in [-1, 1]: leg model, 4 extensions then 4 swings; values are clipped.
    Reward: forward distance (m) minus 0.005 x motor energy; the episode terminates when
    the robot falls or, with a payload ('duck' or 'ball'), the payload touches the ground.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1 / CONTROL_STEP_S)}

    def __init__(self, payload=None, render_mode=None, max_episode_steps=1000,
                 distance_weight=1.0, energy_weight=0.005, drift_weight=0.0, shake_weight=0.0,
                 randomize_dynamics=True, render_width=320, render_height=240):
        if payload not in PAYLOADS:
            raise ValueError(f"payload must be one of {PAYLOADS}, got {payload!r}")
        check_render_mode(self.metadata, render_mode)
        self.payload = payload
        self.render_mode = render_mode
        self.max_episode_steps = int(max_episode_steps)
        self.distance_weight = distance_weight
        self.energy_weight = energy_weight
        self.drift_weight = drift_weight
        self.shake_weight = shake_weight
        self.randomize_dynamics = randomize_dynamics
        self.render_width = int(render_width)
        self.render_height = int(render_height)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(NUM_MOTORS,), dtype=np.float32)
        observation_high = np.concatenate([
            np.full(NUM_MOTORS, ANGLE_OBSERVATION_BOUND_RAD),
            np.full(NUM_MOTORS, MOTOR_SPEED_LIMIT_RAD_S),
            np.full(NUM_MOTORS, OBSERVED_TORQUE_LIMIT_NM),
            np.ones(4),
        ]).astype(np.float32) + np.float32(OBSERVATION_MARGIN)
        self.observation_space = spaces.Box(-observation_high, observation_high, dtype=np.float32)

        self._scene = open_scene(render_mode)

    @property
    def _client(self):
        return self._scene.client

    def _build_scene(self, client):
        """Load the ground, payload and robot; called once, before the start state is saved."""
        configure_physics(client, PHYSICS_STEP_S, SOLVER_ITERATIONS, GRAVITY_MPS2)
        self._ground_id = client.loadURDF("plane.urdf")
        self._payload_id = None
        if self.payload == "duck":
            self._payload_id = client.loadURDF("duck_vhacd.urdf", DUCK_START_POSITION,
                                               DUCK_START_ORIENTATION)
        elif self.payload == "ball":
            self._payload_id = client.loadURDF(
                "sphere_small.urdf", BALL_START_POSITION,
                globalScaling=BALL_RADIUS_M / SMALL_SPHERE_URDF_RADIUS_M)
            client.changeDynamics(self._payload_id, -1, mass=BALL_MASS_KG,
                                  localInertiaDiagonal=BALL_INERTIA_DIAGONAL,
                                  rollingFriction=BALL_ROLLING_FRICTION,
                                  spinningFriction=BALL_ROLLING_FRICTION)
        self._robot_id = client.loadURDF("quadruped/minitaur.urdf", BASE_START_POSITION,
                                         BASE_START_ORIENTATION,
                                         flags=pybullet.URDF_USE_SELF_COLLISION)

        joint_ids = {}
        self._leg_link_ids, self._motor_link_ids, self._foot_link_ids = [], [], []
        for joint_id in range(client.getNumJoints(self._robot_id)):
            info = client.getJointInfo(self._robot_id, joint_id)
            joint_ids[info[1].decode()] = joint_id
            link_name = info[12].decode()
            if link_name.startswith("motor_"):
                self._motor_link_ids.append(joint_id)
            elif link_name.startswith(("upper_leg_", "lower_leg_")):
                self._leg_link_ids.append(joint_id)
                if link_name.startswith("lower_leg_"):
                    self._foot_link_ids.append(joint_id)
        self._motor_ids = [joint_ids[name] for name in MOTOR_JOINT_NAMES]
        self._nominal_base_mass_kg = client.getDynamicsInfo(self._robot_id, -1)[0]
        self._nominal_leg_mass_kg = client.getDynamicsInfo(self._robot_id, self._leg_link_ids[0])[0]
        self._nominal_motor_mass_kg = client.getDynamicsInfo(self._robot_id, self._motor_link_ids[0])[0]
        self._nominal_foot_friction = client.getDynamicsInfo(self._robot_id, self._foot_link_ids[0])[1]

        for leg_index, leg in enumerate(LEG_NAMES):
            for side_index, side in enumerate("LR"):
                direction = MOTOR_DIRECTIONS[2 * leg_index + side_index]
                motor_id = joint_ids[f"motor_{leg}{side}_joint"]
                knee_id = joint_ids[f"knee_{leg}{side}_link"]
                client.resetJointState(self._robot_id, motor_id, direction * MOTOR_START_ANGLE_RAD, 0.0)
                client.resetJointState(self._robot_id, knee_id, direction * KNEE_START_ANGLE_RAD, 0.0)
                # Free the joints: the motor model drives motors by torque, knees are passive.
                for free_id in (motor_id, knee_id):
                    client.setJointMotorControl2(self._robot_id, free_id, pybullet.VELOCITY_CONTROL,
                                                 targetVelocity=0.0, force=0.0)
            client.createConstraint(
                self._robot_id, joint_ids[f"knee_{leg}R_link"],
                self._robot_id, joint_ids[f"knee_{leg}L_link"],
                pybullet.JOINT_POINT2POINT, [0, 0, 0],
                KNEE_PIVOT_ON_RIGHT_LINK, KNEE_PIVOT_ON_LEFT_LINK)

    def _draw_dynamics(self):
        """Set masses and friction and return (battery voltage, motor damping) for this episode."""
        if self.randomize_dynamics:
            rng = self.np_random
            base_mass = self._nominal_base_mass_kg * (1.0 + rng.uniform(*BASE_MASS_RELATIVE_RANGE))
            leg_mass = self._nominal_leg_mass_kg * (1.0 + rng.uniform(*LEG_MASS_RELATIVE_RANGE))
            motor_mass = self._nominal_motor_mass_kg * (1.0 + rng.uniform(*LEG_MASS_RELATIVE_RANGE))
            battery_voltage_v = rng.uniform(*BATTERY_VOLTAGE_RANGE_V)
            viscous_damping_nms = rng.uniform(*MOTOR_VISCOUS_DAMPING_RANGE_NMS)
            foot_friction = rng.uniform(*FOOT_FRICTION_RANGE)
        else:
            base_mass, leg_mass = self._nominal_base_mass_kg, self._nominal_leg_mass_kg
            motor_mass, foot_friction = self._nominal_motor_mass_kg, self._nominal_foot_friction
            battery_voltage_v, viscous_damping_nms = MOTOR_VOLTAGE_V, MOTOR_VISCOUS_DAMPING_NMS
        client = self._client
        client.changeDynamics(self._robot_id, -1, mass=base_mass)
        for link_id in self._leg_link_ids:
            client.changeDynamics(self._robot_id, link_id, mass=leg_mass)
        for link_id in self._motor_link_ids:
            client.changeDynamics(self._robot_id, link_id, mass=motor_mass)
        for link_id in self._foot_link_ids:
            client.changeDynamics(self._robot_id, link_id, lateralFriction=foot_friction)
        return battery_voltage_v, viscous_damping_nms

    def _motor_state(self):
        states = self._client.getJointStates(self._robot_id, self._motor_ids)
        angles = np.array([s[0] for s in states]) * MOTOR_DIRECTIONS
        velocities = np.array([s[1] for s in states]) * MOTOR_DIRECTIONS
        return angles, velocities

    def _physics_step(self, desired_angles):
        """Drive the motors toward desired_angles through the motor model for one physics step."""
        angles, velocities = self._motor_state()
        applied, self._observed_torques = motor_torques(
            desired_angles, angles, velocities, self._battery_voltage_v, self._viscous_damping_nms)
        # Overheat protection: count consecutive physics steps above the torque limit.
        hot = np.abs(applied) > OVERHEAT_TORQUE_NM
        self._overheat_steps = np.where(hot, self._overheat_steps + 1, 0)
        self._motor_enabled &= self._overheat_steps <= OVERHEAT_TIME_S / PHYSICS_STEP_S
        applied = np.where(self._motor_enabled, applied, 0.0) * MOTOR_DIRECTIONS
        self._client.setJointMotorControlArray(self._robot_id, self._motor_ids,
                                               pybullet.TORQUE_CONTROL, forces=applied.tolist())
        self._client.stepSimulation()

    def _observation(self):
        angles, velocities = self._motor_state()
        _, orientation = self._client.getBasePositionAndOrientation(self._robot_id)
        observation = np.concatenate([angles, velocities, self._observed_torques, orientation])
        return observation.astype(np.float32), velocities

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._scene.reset(self._build_scene)
        self._battery_voltage_v, self._viscous_damping_nms = self._draw_dynamics()
        self._observed_torques = np.zeros(NUM_MOTORS)
        self._overheat_steps = np.zeros(NUM_MOTORS, dtype=np.int64)
        self._motor_enabled = np.ones(NUM_MOTORS, dtype=bool)
        # Let the robot settle on its feet (and the payload on its back) before the episode.
        standing_angles = np.full(NUM_MOTORS, MOTOR_START_ANGLE_RAD)
        for _ in range(SETTLE_PHYSICS_STEPS):
            self._physics_step(standing_angles)
        self._step_count = 0
        self._last_base_position = np.array(self._client.getBasePositionAndOrientation(self._robot_id)[0])
        observation, _ = self._observation()
        if self.render_mode == "human":
            self.render()
        return observation, {}

    def step(self, action):
        desired_angles = leg_model_to_motor_angles(np.clip(action, -1.0, 1.0))
        for _ in range(PHYSICS_SUBSTEPS):
            self._physics_step(desired_angles)
        self._step_count += 1

        observation, velocities = self._observation()
        position, orientation = self._client.getBasePositionAndOrientation(self._robot_id)
        position = np.array(position)
        moved = position - self._last_base_position
        self._last_base_position = position
        # As in the old env: power of the last physics step times one physics step.
        energy_j = abs(float(np.dot(self._observed_torques, velocities))) * PHYSICS_STEP_S
        reward = (self.distance_weight * moved[0] - self.energy_weight * energy_j
                  - self.drift_weight * abs(moved[1]) - self.shake_weight * abs(moved[2]))

        up_dot = self._client.getMatrixFromQuaternion(orientation)[8]
        fallen = up_dot < FALLEN_UP_DOT_MIN or position[2] < FALLEN_BASE_HEIGHT_M
        payload_lost = (self._payload_id is not None and
                        len(self._client.getContactPoints(self._payload_id, self._ground_id)) > 0)
        terminated = bool(fallen or payload_lost)
        truncated = self._step_count >= self.max_episode_steps
        info = {"forward_m": float(moved[0]), "energy_j": energy_j, "fallen": bool(fallen),
                "payload_lost": bool(payload_lost)}
        if self.render_mode == "human":
            self.render()
        return observation, float(reward), terminated, truncated, info

    def render(self):
        base_position, _ = self._client.getBasePositionAndOrientation(self._robot_id)
        return self._scene.render_orbit_for_mode(
            self.render_mode, base_position, CAMERA_DISTANCE_M, CAMERA_YAW_DEG, CAMERA_PITCH_DEG,
            self.render_width, self.render_height, frame_period_s=CONTROL_STEP_S)

    def close(self):
        self._scene.close()
