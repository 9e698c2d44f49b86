"""The MIT racecar drives to a ball: pybullet's RacecarGymEnv task, written for gymnasium.

Dynamics, reward and episode length follow the RacecarGymEnv of the old pybullet_envs package,
so that scores compare with estool's `bullet_racecar` (uniform random actions score about -110):

- stadium.sdf, racecar/racecar_differential.urdf with its differential gear constraints, and
  sphere2.urdf (radius 0.5 m) from pybullet_data; gravity 10 m/s^2, time step 0.01 s.
- action (2,): [throttle, steering]; wheel target speed = 20 rad/s x throttle (max force 20 on
  the two driven links), steering angle = 0.5 rad x steering. Values outside [-1, 1] are applied
  as given, as the old env did (estool's racecar network has a linear output).
- each action runs 50 physics steps; the episode has 1002 physics steps (the old env's
  counter test `> 1000` lets a 21st action run 2 steps) and then truncates: 21 actions.
- observation (2,): the ball's x, y in the car's frame (m).
- reward: minus the distance (m) from the chassis to the ball after the action; the old env
  took the first of getClosestPoints' results, which is the chassis (base link).
- the ball lies 5 to 7 m from the start at a uniform random bearing, drawn from self.np_random.

The scene is loaded and the car settled (100 physics steps, as the old env did on every reset)
once; each reset restores that saved state and moves the resting ball to its new place.
Motor commands are not part of a saved state and need no reset: every action sets the driven
and steering joints, and the other joints stay released as loaded.
"""

from __future__ import annotations

import math
import os
import time

import gymnasium
import numpy as np
import pybullet_data
from gymnasium import spaces

from custom_envs.bullet_scene import check_render_mode, configure_physics, open_scene

TIME_STEP_S = 0.01
GRAVITY_M_S2 = 10.0
PYBULLET_DEFAULT_SOLVER_ITERATIONS = 50
PHYSICS_STEPS_PER_ACTION = 50
# The old env stopped when its counter exceeded 1000; counting as it did, that is 1002 steps.
PHYSICS_STEPS_PER_EPISODE = 1002
SETTLE_PHYSICS_STEPS = 100
CAR_START_POSITION_M = (0.0, 0.0, 0.2)
BALL_DROP_HEIGHT_M = 1.0
BALL_DISTANCE_RANGE_M = (5.0, 7.0)
# Far enough for any place the car can reach: getClosestPoints returns nothing beyond it.
CLOSEST_POINTS_RANGE_M = 10000.0

# racecar_differential.urdf joint indices and the old env's gains.
STEERING_JOINTS = (0, 2)
DRIVEN_JOINTS = (8, 15)
MAX_WHEEL_FORCE = 20.0
WHEEL_SPEED_PER_ACTION_RAD_S = 20.0
STEERING_ANGLE_PER_ACTION_RAD = 0.5
# (parent link, child link, gear ratio, auxiliary link or None): the two differentials
# and the front wheels' coupling to them.
GEAR_CONSTRAINTS = (
    (9, 11, 1.0, None),
    (10, 13, -1.0, None),
    (9, 13, -1.0, None),
    (16, 18, 1.0, None),
    (16, 19, -1.0, None),
    (17, 19, -1.0, None),
    (1, 18, -1.0, 15),
    (3, 19, -1.0, 15),
)
GEAR_MAX_FORCE = 10000.0

OBSERVATION_LIMIT_M = 1000.0


class RacecarEnv(gymnasium.Env):
    """Drive the racecar as close to the ball as possible; see the module docstring."""

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "render_fps": 1.0 / (TIME_STEP_S * PHYSICS_STEPS_PER_ACTION),  # one frame per action
    }

    def __init__(self, render_mode: str | None = None, render_width: int = 320, render_height: int = 240):
        check_render_mode(self.metadata, render_mode)
        self.render_mode = render_mode
        self.render_width = render_width
        self.render_height = render_height
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(
            -OBSERVATION_LIMIT_M, OBSERVATION_LIMIT_M, shape=(2,), dtype=np.float32
        )
        self._scene = open_scene(render_mode)
        self._car_id = -1
        self._ball_id = -1
        self._ball_rest_height_m = 0.0
        self._physics_steps_taken = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._scene.reset(self._build_scene)
        client = self._scene.client
        distance_m = self.np_random.uniform(*BALL_DISTANCE_RANGE_M)
        bearing_rad = self.np_random.uniform(0.0, 2.0 * math.pi)
        ball_position = (
            distance_m * math.sin(bearing_rad),
            distance_m * math.cos(bearing_rad),
            self._ball_rest_height_m,
        )
        client.resetBasePositionAndOrientation(self._ball_id, ball_position, (0.0, 0.0, 0.0, 1.0))
        client.resetBaseVelocity(self._ball_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._physics_steps_taken = 0
        if self.render_mode == "human":
            self.render()
        return self._observation(), {}

    def step(self, action):
        client = self._scene.client
        wheel_speed_rad_s = float(action[0]) * WHEEL_SPEED_PER_ACTION_RAD_S
        steering_angle_rad = float(action[1]) * STEERING_ANGLE_PER_ACTION_RAD
        for joint in DRIVEN_JOINTS:
            client.setJointMotorControl2(
                self._car_id,
                joint,
                client.VELOCITY_CONTROL,
                targetVelocity=wheel_speed_rad_s,
                force=MAX_WHEEL_FORCE,
            )
        for joint in STEERING_JOINTS:
            client.setJointMotorControl2(
                self._car_id, joint, client.POSITION_CONTROL, targetPosition=steering_angle_rad
            )
        num_steps = min(PHYSICS_STEPS_PER_ACTION, PHYSICS_STEPS_PER_EPISODE - self._physics_steps_taken)
        for _ in range(num_steps):
            client.stepSimulation()
            if self.render_mode == "human":
                time.sleep(TIME_STEP_S)  # watch it in real time
        self._physics_steps_taken += num_steps
        truncated = self._physics_steps_taken >= PHYSICS_STEPS_PER_EPISODE
        if self.render_mode == "human":
            self.render()
        return self._observation(), -self._chassis_to_ball_m(), False, truncated, {}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        client = self._scene.client
        car_position, car_orientation = client.getBasePositionAndOrientation(self._car_id)
        if self.render_mode == "human":
            car_yaw_deg = math.degrees(client.getEulerFromQuaternion(car_orientation)[2])
            self._scene.point_gui_camera(
                car_position, distance_m=4.0, yaw_deg=car_yaw_deg - 90.0, pitch_deg=-35.0
            )
            return None
        ball_position, _ = client.getBasePositionAndOrientation(self._ball_id)
        # Stand behind the car on the line from the ball through it, so both are in view.
        dx, dy = ball_position[0] - car_position[0], ball_position[1] - car_position[1]
        horizontal_m = math.hypot(dx, dy)
        if horizontal_m < 1e-6:
            dx, dy, horizontal_m = 1.0, 0.0, 1.0
        ux, uy = dx / horizontal_m, dy / horizontal_m
        eye = (car_position[0] - 3.0 * ux, car_position[1] - 3.0 * uy, car_position[2] + 2.5)
        target = (
            0.5 * (car_position[0] + ball_position[0]),
            0.5 * (car_position[1] + ball_position[1]),
            0.3,
        )
        return self._scene.render_look_at(eye, target, self.render_width, self.render_height)

    def close(self):
        self._scene.close()

    def _build_scene(self, client) -> None:
        data_path = pybullet_data.getDataPath()
        # pybullet's default solver; sorted contact pairs so that once the car touches the ball an
        # episode still depends on its seed only, not on the episodes this env played before.
        configure_physics(client, TIME_STEP_S, PYBULLET_DEFAULT_SOLVER_ITERATIONS, -GRAVITY_M_S2)
        client.loadSDF(os.path.join(data_path, "stadium.sdf"))
        # Dropped where the car cannot reach during settling; each reset moves it.
        self._ball_id = client.loadURDF(
            os.path.join(data_path, "sphere2.urdf"), (0.0, 6.0, BALL_DROP_HEIGHT_M)
        )
        self._car_id = client.loadURDF(
            os.path.join(data_path, "racecar/racecar_differential.urdf"),
            CAR_START_POSITION_M,
            useFixedBase=False,
        )
        for joint in range(client.getNumJoints(self._car_id)):
            # Release every joint: the URDF's default motors would hold the wheels still.
            client.setJointMotorControl2(
                self._car_id, joint, client.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0
            )
        for parent_link, child_link, gear_ratio, aux_link in GEAR_CONSTRAINTS:
            constraint = client.createConstraint(
                self._car_id,
                parent_link,
                self._car_id,
                child_link,
                jointType=client.JOINT_GEAR,
                jointAxis=(0.0, 1.0, 0.0),
                parentFramePosition=(0.0, 0.0, 0.0),
                childFramePosition=(0.0, 0.0, 0.0),
            )
            gear_options = {"gearRatio": gear_ratio, "maxForce": GEAR_MAX_FORCE}
            if aux_link is not None:
                gear_options["gearAuxLink"] = aux_link
            client.changeConstraint(constraint, **gear_options)
        for _ in range(SETTLE_PHYSICS_STEPS):
            client.stepSimulation()
        self._ball_rest_height_m = client.getBasePositionAndOrientation(self._ball_id)[0][2]

    def _observation(self) -> np.ndarray:
        client = self._scene.client
        car_position, car_orientation = client.getBasePositionAndOrientation(self._car_id)
        ball_position, _ = client.getBasePositionAndOrientation(self._ball_id)
        world_to_car_position, world_to_car_orientation = client.invertTransform(
            car_position, car_orientation
        )
        ball_in_car, _ = client.multiplyTransforms(
            world_to_car_position, world_to_car_orientation, ball_position, (0.0, 0.0, 0.0, 1.0)
        )
        return np.array(ball_in_car[:2], dtype=np.float32)

    def _chassis_to_ball_m(self) -> float:
        points = self._scene.client.getClosestPoints(
            self._car_id, self._ball_id, CLOSEST_POINTS_RANGE_M, linkIndexA=-1
        )
        # Out of range cannot happen on the stadium floor; the old env scored it -1000.
        return float(points[0][8]) if points else 1000.0
