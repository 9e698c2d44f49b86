"""A pybullet world that an environment builds once and restores on every reset.

Loading URDF/SDF models is the slow part of a pybullet reset (about 110 ms for the racecar
stadium); restoring a saved in-memory state costs a fraction of that. Usage:

    scene = BulletScene(gui=False)                 # DIRECT (offscreen) or GUI
    built_now = scene.reset(build)                 # first call: build(scene.client), saveState;
                                                   # every call, first included: restoreState
    frame = scene.render_look_at(eye, target, 320, 240)   # (240, 320, 3) uint8, ER_TINY_RENDERER
    scene.close()

Because the first reset restores the state saved right after building, like every later
reset, the first episode of a fresh environment starts from exactly the same state as the
rest. Motor settings (setJointMotorControl2) are not part of a saved state: set them again
after `reset`.

Helpers shared by the pybullet envs: `check_render_mode`, `open_scene` (falls back to DIRECT
without a display), `configure_physics`, and `BulletScene.render_orbit_for_mode` (a render()
for either render mode, pacing the GUI window at real time).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
import pybullet
import pybullet_data
from pybullet_utils.bullet_client import BulletClient


def check_render_mode(metadata: dict, render_mode: str | None) -> None:
    """Raise ValueError unless render_mode is None or one of metadata['render_modes']."""
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(
            f"render_mode must be one of {metadata['render_modes']} or None, got {render_mode!r}"
        )


def configure_physics(
    client: BulletClient, time_step_s: float, solver_iterations: int, gravity_z_mps2: float
) -> None:
    """Find models in pybullet_data, set solver, time step and gravity (along z, signed)."""
    client.setAdditionalSearchPath(pybullet_data.getDataPath())
    # Sorted contact pairs make restoreState replay exactly, whatever ran before.
    client.setPhysicsEngineParameter(numSolverIterations=solver_iterations,
                                     deterministicOverlappingPairs=1)
    client.setTimeStep(time_step_s)
    client.setGravity(0, 0, gravity_z_mps2)


class BulletScene:
    """Owns one pybullet connection, a saved start state, an offscreen camera, GUI pacing."""

    def __init__(self, gui: bool = False):
        if gui and sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise RuntimeError(
                "render_mode='human' opens pybullet's GUI and needs a display (DISPLAY is not set); "
                "use render_mode='rgb_array' to render offscreen"
            )
        self.gui = gui
        self.client = BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        if gui:
            # The side panels hide the scene and slow the window down.
            self.client.configureDebugVisualizer(pybullet.COV_ENABLE_GUI, 0)
        self._start_state_id: int | None = None
        self._last_frame_time_s: float | None = None

    @property
    def is_built(self) -> bool:
        return self._start_state_id is not None

    def reset(self, build: Callable[[BulletClient], None]) -> bool:
        """Restore the start state, building the scene first if this is the first call.

        `build(client)` loads the models and sets gravity and time step; the state right after
        it is saved and restored on this and every later call. Returns True if it built now.
        """
        built_now = not self.is_built
        if built_now:
            build(self.client)
            self._start_state_id = self.client.saveState()
        self.client.restoreState(stateId=self._start_state_id)
        return built_now

    def render_look_at(
        self,
        eye_position: Sequence[float],
        target_position: Sequence[float],
        width: int,
        height: int,
        fov_deg: float = 60.0,
        near_m: float = 0.1,
        far_m: float = 100.0,
    ) -> np.ndarray:
        """An RGB frame (height, width, 3) uint8 from a camera at eye looking at target (z up)."""
        view_matrix = self.client.computeViewMatrix(
            cameraEyePosition=list(eye_position),
            cameraTargetPosition=list(target_position),
            cameraUpVector=[0.0, 0.0, 1.0],
        )
        return self._render(view_matrix, width, height, fov_deg, near_m, far_m)

    def render_orbit(
        self,
        target_position: Sequence[float],
        distance_m: float,
        yaw_deg: float,
        pitch_deg: float,
        width: int,
        height: int,
        fov_deg: float = 60.0,
        near_m: float = 0.1,
        far_m: float = 100.0,
    ) -> np.ndarray:
        """An RGB frame (height, width, 3) uint8 from a camera orbiting target (pybullet's yaw/pitch)."""
        view_matrix = self.client.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=list(target_position),
            distance=distance_m,
            yaw=yaw_deg,
            pitch=pitch_deg,
            roll=0.0,
            upAxisIndex=2,
        )
        return self._render(view_matrix, width, height, fov_deg, near_m, far_m)

    def point_gui_camera(
        self, target_position: Sequence[float], distance_m: float, yaw_deg: float, pitch_deg: float
    ) -> None:
        """Aim the GUI window's camera; does nothing in DIRECT mode."""
        if self.gui:
            self.client.resetDebugVisualizerCamera(
                cameraDistance=distance_m,
                cameraYaw=yaw_deg,
                cameraPitch=pitch_deg,
                cameraTargetPosition=list(target_position),
            )

    def render_orbit_for_mode(
        self,
        render_mode: str | None,
        target_position: Sequence[float],
        distance_m: float,
        yaw_deg: float,
        pitch_deg: float,
        width: int,
        height: int,
        frame_period_s: float,
    ) -> np.ndarray | None:
        """An env's render() with an orbiting camera: the frame for 'rgb_array'; for 'human'
        aim the GUI camera, wait until frame_period_s has passed since the last frame and
        return None; None for no render_mode."""
        if render_mode == "rgb_array":
            return self.render_orbit(target_position, distance_m, yaw_deg, pitch_deg, width, height)
        if render_mode == "human":
            self.point_gui_camera(target_position, distance_m, yaw_deg, pitch_deg)
            self._wait_for_real_time(frame_period_s)
        return None

    def _wait_for_real_time(self, frame_period_s: float) -> None:
        # Simulation outruns real time; a window shown that fast is no use to watch.
        now_s = time.monotonic()
        if self._last_frame_time_s is not None:
            time.sleep(max(0.0, frame_period_s - (now_s - self._last_frame_time_s)))
        self._last_frame_time_s = time.monotonic()

    def close(self) -> None:
        """Disconnect; safe to call more than once."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None
            self._start_state_id = None

    def _render(self, view_matrix, width, height, fov_deg, near_m, far_m) -> np.ndarray:
        projection_matrix = self.client.computeProjectionMatrixFOV(
            fov=fov_deg, aspect=width / height, nearVal=near_m, farVal=far_m
        )
        _, _, rgba, _, _ = self.client.getCameraImage(
            width=width,
            height=height,
            viewMatrix=view_matrix,
            projectionMatrix=projection_matrix,
            renderer=pybullet.ER_TINY_RENDERER,
        )
        # rgba is a flat sequence or an array depending on how pybullet was built.
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()


def open_scene(render_mode: str | None) -> BulletScene:
    """A BulletScene with a GUI window for render_mode 'human' where a display exists."""
    if render_mode == "human":
        try:
            return BulletScene(gui=True)
        except RuntimeError as error:  # no display: run headless so the env still works
            gymnasium.logger.warn(f"{error}; running headless instead")
    return BulletScene(gui=False)
