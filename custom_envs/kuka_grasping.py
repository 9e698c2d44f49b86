"""Kuka iiwa arm that grasps a block from a tray, given the block's position.

A gymnasium rewrite of pybullet's old KukaGymEnv (continuous actions) with the same
scene, inverse-kinematics control, observation and reward, so scores compare with
estool's. The gripper descends on its own; the policy steers it in x, y and yaw. When
the gripper reaches the tray it closes and lifts, and the episode ends. The scene is
loaded once; every reset restores the state saved right after loading.
"""

import math

import gymnasium
import numpy as np
import pybullet
from gymnasium import spaces

from custom_envs.bullet_scene import check_render_mode, configure_physics, open_scene

PHYSICS_STEP_S = 1.0 / 240.0
SOLVER_ITERATIONS = 150
GRAVITY_MPS2 = -10.0

ARM_BASE_POSITION = (-0.1, 0.0, 0.07)
# Start angles (rad) of the 14 joints: 7 arm joints, gripper yaw, then the two fingers.
ARM_START_JOINT_ANGLES = (0.006418, 0.413184, -0.011401, -1.589317, 0.005379, 1.137684,
                          -0.006539, 0.000048, -0.299912, 0.0, -0.000043, 0.299960, 0.0, -0.000200)
NUM_ARM_JOINTS = 7
END_EFFECTOR_LINK = 6
GRIPPER_LINK = 7
GRIPPER_YAW_JOINT = 7
LEFT_FINGER_JOINT, RIGHT_FINGER_JOINT = 8, 11
FINGER_TIP_JOINTS = (10, 13)
ARM_MAX_FORCE_N = 200.0
ARM_MAX_VELOCITY_RAD_S = 0.35
ARM_POSITION_GAIN = 0.3
ARM_VELOCITY_GAIN = 1.0
LEFT_FINGER_FORCE_N = 2.0
RIGHT_FINGER_FORCE_N = 2.5
FINGER_TIP_FORCE_N = 2.0
IK_JOINT_DAMPING = (0.00001,) * 14
# The gripper points straight down.
GRIPPER_DOWN_EULER = (0.0, -math.pi, 0.0)

END_EFFECTOR_START = (0.537, 0.0, 0.5)
END_EFFECTOR_X_RANGE_M = (0.50, 0.65)
END_EFFECTOR_Y_RANGE_M = (-0.17, 0.22)
MOVE_PER_ACTION_M = 0.005
YAW_PER_ACTION_RAD = 0.05
DESCENT_PER_STEP_M = 0.002
OPEN_FINGER_ANGLE_RAD = 0.3
YAW_COST_WEIGHT = 10.0  # only the yaw command is penalised, as in the old env

TABLE_POSITION = (0.5, 0.0, -0.82)
TRAY_POSITION = (0.64, 0.075, -0.19)
TRAY_ORIENTATION = (0.0, 0.0, 1.0, 0.0)
PLANE_POSITION = (0.0, 0.0, -1.0)
BLOCK_X_RANGE_M = (0.55, 0.67)
BLOCK_Y_RANGE_M = (0.0, 0.2)
BLOCK_YAW_RANGE_RAD = (1.57, 1.57 + math.pi)  # the old env started at 1.57, not pi / 2
BLOCK_DROP_HEIGHT_M = -0.15

# Grasp: once the arm comes within this distance of the tray, close the fingers and lift.
TRAY_CONTACT_DISTANCE_M = 0.005
CLOSE_PHYSICS_STEPS = 100
CLOSE_RISE_PER_STEP_M = 0.0001
LIFT_MAX_PHYSICS_STEPS = 1000
LIFT_RISE_PER_STEP_M = 0.001
LIFT_STOP_BLOCK_HEIGHT_M = 0.23
LIFT_STOP_END_EFFECTOR_HEIGHT_M = 0.5
GRASP_SUCCESS_BLOCK_HEIGHT_M = 0.2
GRASP_SUCCESS_REWARD = 10000.0
DISTANCE_REWARD_WEIGHT = 10.0
NO_DISTANCE_REWARD = -1000.0  # the old env's value if no distance could be measured

OBSERVATION_BOUND = 100.0
# The camera looks at a point between the arm's base and the tray, so both are in view.
CAMERA_TARGET = (0.3, 0.0, -0.1)
CAMERA_DISTANCE_M = 1.3
CAMERA_YAW_DEG = 180.0
CAMERA_PITCH_DEG = -40.0


class KukaGraspingEnv(gymnasium.Env):
    """Steer a descending Kuka gripper over a randomly placed block so that it grasps it.

    Observation (9): gripper position (3, m) and Euler angles (3, rad) in the world, then
    the block's x, y (m) and yaw (rad) in the gripper's frame.
    Action (3) in [-1, 1]: x and y moves of 5 mm, a yaw turn of 0.05 rad; values clipped.
    Reward per step: -10 x block-to-hand distance (m) - 10 x |yaw turn|, plus 10000 at the
    end if the block was lifted above 0.2 m. Terminates after the grasp attempt.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1 / PHYSICS_STEP_S)}

    def __init__(self, render_mode=None, max_episode_steps=1000,
                 render_width=320, render_height=240):
        check_render_mode(self.metadata, render_mode)
        self.render_mode = render_mode
        self.max_episode_steps = int(max_episode_steps)
        self.render_width = int(render_width)
        self.render_height = int(render_height)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.observation_space = spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, shape=(9,),
                                            dtype=np.float32)
        self._scene = open_scene(render_mode)

    @property
    def _client(self):
        return self._scene.client

    def _build_scene(self, client):
        """Load plane, table, block, arm and tray; called once, before the start state is saved."""
        configure_physics(client, PHYSICS_STEP_S, SOLVER_ITERATIONS, GRAVITY_MPS2)
        client.loadURDF("plane.urdf", PLANE_POSITION)
        client.loadURDF("table/table.urdf", TABLE_POSITION)
        self._block_id = client.loadURDF("block.urdf", (BLOCK_X_RANGE_M[0], 0.0, BLOCK_DROP_HEIGHT_M))
        self._arm_id = client.loadSDF("kuka_iiwa/kuka_with_gripper2.sdf")[0]
        client.resetBasePositionAndOrientation(self._arm_id, ARM_BASE_POSITION, (0, 0, 0, 1))
        for joint_id, angle in enumerate(ARM_START_JOINT_ANGLES):
            client.resetJointState(self._arm_id, joint_id, angle)
        self._tray_id = client.loadURDF("tray/tray.urdf", TRAY_POSITION, TRAY_ORIENTATION)
        self._gripper_down = client.getQuaternionFromEuler(GRIPPER_DOWN_EULER)

    def _hold_start_pose(self):
        """Point every joint motor at its start angle (motor targets are not in a saved state)."""
        for joint_id, angle in enumerate(ARM_START_JOINT_ANGLES):
            self._client.setJointMotorControl2(self._arm_id, joint_id, pybullet.POSITION_CONTROL,
                                               targetPosition=angle, force=ARM_MAX_FORCE_N)

    def _command_gripper(self, dx_m, dy_m, dz_m, dyaw_rad, finger_angle_rad):
        """Move the end-effector target by (dx, dy, dz), turn it by dyaw, and set the fingers."""
        target = self._end_effector_target
        target[0] = float(np.clip(target[0] + dx_m, *END_EFFECTOR_X_RANGE_M))
        target[1] = float(np.clip(target[1] + dy_m, *END_EFFECTOR_Y_RANGE_M))
        target[2] += dz_m
        self._gripper_yaw_rad += dyaw_rad
        client = self._client
        joint_angles = client.calculateInverseKinematics(
            self._arm_id, END_EFFECTOR_LINK, target, self._gripper_down,
            jointDamping=IK_JOINT_DAMPING)
        for joint_id in range(NUM_ARM_JOINTS):
            client.setJointMotorControl2(
                self._arm_id, joint_id, pybullet.POSITION_CONTROL,
                targetPosition=joint_angles[joint_id], targetVelocity=0.0, force=ARM_MAX_FORCE_N,
                maxVelocity=ARM_MAX_VELOCITY_RAD_S, positionGain=ARM_POSITION_GAIN,
                velocityGain=ARM_VELOCITY_GAIN)
        client.setJointMotorControl2(self._arm_id, GRIPPER_YAW_JOINT, pybullet.POSITION_CONTROL,
                                     targetPosition=self._gripper_yaw_rad, force=ARM_MAX_FORCE_N)
        client.setJointMotorControl2(self._arm_id, LEFT_FINGER_JOINT, pybullet.POSITION_CONTROL,
                                     targetPosition=-finger_angle_rad, force=LEFT_FINGER_FORCE_N)
        client.setJointMotorControl2(self._arm_id, RIGHT_FINGER_JOINT, pybullet.POSITION_CONTROL,
                                     targetPosition=finger_angle_rad, force=RIGHT_FINGER_FORCE_N)
        for joint_id in FINGER_TIP_JOINTS:
            client.setJointMotorControl2(self._arm_id, joint_id, pybullet.POSITION_CONTROL,
                                         targetPosition=0.0, force=FINGER_TIP_FORCE_N)

    def _grasp(self):
        """Close the fingers while barely rising, then lift until the block or hand is high."""
        client = self._client
        for close_step in range(CLOSE_PHYSICS_STEPS):
            finger_angle = OPEN_FINGER_ANGLE_RAD * (1 - close_step / CLOSE_PHYSICS_STEPS)
            self._command_gripper(0.0, 0.0, CLOSE_RISE_PER_STEP_M, 0.0, finger_angle)
            client.stepSimulation()
        for _ in range(LIFT_MAX_PHYSICS_STEPS):
            self._command_gripper(0.0, 0.0, LIFT_RISE_PER_STEP_M, 0.0, 0.0)
            client.stepSimulation()
            block_height = client.getBasePositionAndOrientation(self._block_id)[0][2]
            hand_height = client.getLinkState(self._arm_id, END_EFFECTOR_LINK)[0][2]
            if block_height > LIFT_STOP_BLOCK_HEIGHT_M or hand_height > LIFT_STOP_END_EFFECTOR_HEIGHT_M:
                break

    def _observation(self):
        client = self._client
        gripper_position, gripper_orientation = client.getLinkState(self._arm_id, GRIPPER_LINK)[:2]
        block_position, block_orientation = client.getBasePositionAndOrientation(self._block_id)
        world_to_gripper = client.invertTransform(gripper_position, gripper_orientation)
        block_in_gripper, block_orientation_in_gripper = client.multiplyTransforms(
            *world_to_gripper, block_position, block_orientation)
        block_yaw_in_gripper = client.getEulerFromQuaternion(block_orientation_in_gripper)[2]
        return np.array([*gripper_position, *client.getEulerFromQuaternion(gripper_orientation),
                         block_in_gripper[0], block_in_gripper[1], block_yaw_in_gripper],
                        dtype=np.float32)

    def _hand_to_block_distance_m(self):
        points = self._client.getClosestPoints(self._block_id, self._arm_id, 1000.0,
                                               linkIndexA=-1, linkIndexB=END_EFFECTOR_LINK)
        return min((point[8] for point in points), default=None)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._scene.reset(self._build_scene)
        rng = self.np_random
        block_position = (rng.uniform(*BLOCK_X_RANGE_M), rng.uniform(*BLOCK_Y_RANGE_M),
                          BLOCK_DROP_HEIGHT_M)
        block_orientation = self._client.getQuaternionFromEuler((0.0, 0.0, rng.uniform(*BLOCK_YAW_RANGE_RAD)))
        self._client.resetBasePositionAndOrientation(self._block_id, block_position, block_orientation)
        self._hold_start_pose()
        self._end_effector_target = list(END_EFFECTOR_START)
        self._gripper_yaw_rad = 0.0
        self._step_count = 0
        self._client.stepSimulation()
        if self.render_mode == "human":
            self.render()
        return self._observation(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        yaw_turn_rad = action[2] * YAW_PER_ACTION_RAD
        self._command_gripper(action[0] * MOVE_PER_ACTION_M, action[1] * MOVE_PER_ACTION_M,
                              -DESCENT_PER_STEP_M, yaw_turn_rad, OPEN_FINGER_ANGLE_RAD)
        self._client.stepSimulation()
        self._step_count += 1

        reached_tray = len(self._client.getClosestPoints(self._tray_id, self._arm_id,
                                                         TRAY_CONTACT_DISTANCE_M)) > 0
        if reached_tray:
            self._grasp()
        distance_m = self._hand_to_block_distance_m()
        reward = NO_DISTANCE_REWARD if distance_m is None else -DISTANCE_REWARD_WEIGHT * distance_m
        block_height = self._client.getBasePositionAndOrientation(self._block_id)[0][2]
        grasped = block_height > GRASP_SUCCESS_BLOCK_HEIGHT_M
        if grasped:
            reward += GRASP_SUCCESS_REWARD
        reward -= YAW_COST_WEIGHT * abs(yaw_turn_rad)

        truncated = self._step_count >= self.max_episode_steps and not reached_tray
        info = {"grasped": bool(grasped), "block_height_m": block_height}
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(reward), bool(reached_tray), truncated, info

    def render(self):
        return self._scene.render_orbit_for_mode(
            self.render_mode, CAMERA_TARGET, CAMERA_DISTANCE_M, CAMERA_YAW_DEG, CAMERA_PITCH_DEG,
            self.render_width, self.render_height, frame_period_s=PHYSICS_STEP_S)

    def close(self):
        self._scene.close()
