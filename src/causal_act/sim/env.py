"""The gymnasium environment ``causal_act/TransferCube-v0``: ALOHA bimanual cube transfer.

Actions are 14 absolute joint targets (per arm: 6 joints, then the normalized gripper, ACT's convention).
Observations are ``qpos`` (14), ``qvel`` (14) and ``images`` {``top``: H x W x 3 uint8}. Everything about an
episode comes from ``reset(seed=...)`` and the scene: the cube pose from one random stream, the scene's
distractors from another, so a seed puts the cube in the same place in every scene (paired datasets).
"""

from __future__ import annotations

import atexit
import weakref

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from causal_act import ENV_ID, register_env  # noqa: F401  (registered on `import causal_act`; re-exported here)
from causal_act.sim import constants as C
from causal_act.sim.model import apply_look, build_model, place_distractors
from causal_act.sim.pipeline import ImagePipeline
from causal_act.sim.rendering import make_renderer
from causal_act.sim.scene import Look, Scene, load_scene

DOWNSAMPLE_METHODS = ("area", "none")
# What MuJoCo flags, and then silently undoes (it resets the state, or zeroes the controls), when a simulation
# goes unstable: (warning, the quantity, what its index names, what MuJoCo did).
_RESET = "reset the state"
_INSTABILITY_WARNINGS = (
    (mujoco.mjtWarning.mjWARN_BADQACC, "QACC", "DOF", _RESET),
    (mujoco.mjtWarning.mjWARN_BADQVEL, "QVEL", "DOF", _RESET),
    (mujoco.mjtWarning.mjWARN_BADQPOS, "QPOS", "DOF", _RESET),
    (mujoco.mjtWarning.mjWARN_BADCTRL, "CTRL", "actuator", "zeroed the controls"),
)
_OPEN_ENVS: "weakref.WeakSet[TransferCubeEnv]" = weakref.WeakSet()


def _close_renderers() -> None:
    # Free GL contexts before MuJoCo's own exit hook terminates the EGL display; otherwise their
    # finalizers fail noisily at interpreter teardown. Registered after the first renderer exists, so
    # that it runs before MuJoCo's hook (atexit is last-in, first-out).
    for env in list(_OPEN_ENVS):
        env.close()


def area_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks (what cv2's INTER_AREA does for integer factors), rounded half up."""
    if factor == 1:
        return image
    h, w, c = image.shape
    hh, ww = h // factor, w // factor
    # Sum rows of each block, then columns, in uint16 (at most 255 * 16 * 16 for factor 16): 3-4x faster than
    # a float mean over a 5-D view.
    rows = image.reshape(hh, factor, w * c).sum(axis=1, dtype=np.uint16)
    sums = rows.reshape(hh, ww, factor, c).sum(axis=2, dtype=np.uint32)
    area = factor * factor
    return ((sums + area // 2) // area).astype(np.uint8)


class SimulationUnstable(RuntimeError):
    """An episode that cannot go on: an action that is not finite, or a step MuJoCo flagged as unstable (it
    then resets the state or zeroes the controls, so the rest of the episode would measure nothing)."""


class TransferCubeEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / C.CONTROL_DT)}

    def __init__(
        self,
        scene: str | Scene = "distractors",
        image_size: tuple[int, int] = C.CAMERA_SIZE,
        render_size: tuple[int, int] | None = None,
        render_quality: str = "fast",
        cameras: tuple[str, ...] = (C.TOP_CAMERA,),
        physical: bool | None = None,
        render_mode: str | None = None,
    ):
        self.scene = load_scene(scene, physical=physical)
        self.pipeline = ImagePipeline(image_size, render_size, render_quality)
        self.cameras = tuple(cameras)
        self.render_mode = render_mode
        self._compiled = build_model(self.scene, self.pipeline.quality, self.pipeline.render_size)
        self.model = self._compiled.model
        self.data = mujoco.MjData(self.model)
        self._renderer = None  # created on the first render: a GL context must not cross a fork

        m = self.model
        self._cube_geom = m.geom(C.CUBE_GEOM).id
        self._table_geom = m.geom(C.TABLE_GEOM).id
        self._left_finger = m.geom(C.LEFT_FINGER_GEOM).id
        self._right_finger = m.geom(C.RIGHT_FINGER_GEOM).id
        self._cube_qpos = m.jnt_qposadr[m.joint(C.CUBE_JOINT).id]
        self._robot_geoms = np.array(
            [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("vx300s_")]
        )

        low = np.concatenate([m.actuator_ctrlrange[0:6, 0], [0.0], m.actuator_ctrlrange[8:14, 0], [0.0]])
        high = np.concatenate([m.actuator_ctrlrange[0:6, 1], [1.0], m.actuator_ctrlrange[8:14, 1], [1.0]])
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        obs = {
            "qpos": spaces.Box(-np.inf, np.inf, (C.STATE_DIM,), np.float64),
            "qvel": spaces.Box(-np.inf, np.inf, (C.STATE_DIM,), np.float64),
        }
        if self.cameras:
            h, w = self.pipeline.image_size
            obs["images"] = spaces.Dict({cam: spaces.Box(0, 255, (h, w, 3), np.uint8) for cam in self.cameras})
        self.observation_space = spaces.Dict(obs)

        self._t = 0
        self._max_reward = 0
        self._seed: int | None = None
        self._distractors = ()
        self._look = Look()
        self._look_applied = False

    # ------------------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # still reproducible: draw the episode seed from gymnasium's seeded generator
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self._seed = int(seed)
        cube_rng = np.random.default_rng([self._seed, 0])
        scene_rng = np.random.default_rng([self._seed, 1])

        self._distractors = self.scene.sample_distractors(scene_rng)
        place_distractors(self._compiled, self._distractors, self.scene.physical)
        self._look = self.scene.sample_look(scene_rng)
        if self._look != Look() or self._look_applied:  # gym-aloha's look stays untouched until a factor is set
            apply_look(self._compiled, self._look)
            self._look_applied = True

        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:16] = C.START_ARM_POSE
        self.data.ctrl[:16] = C.START_ARM_POSE
        cube_xy = (cube_rng.uniform(*C.CUBE_X_RANGE), cube_rng.uniform(*C.CUBE_Y_RANGE))
        self.data.qpos[self._cube_qpos : self._cube_qpos + 7] = (*cube_xy, C.CUBE_SPAWN_Z, 1, 0, 0, 0)
        mujoco.mj_forward(self.model, self.data)
        self._t = 0
        self._max_reward = 0
        return self._observation(), self._info(reward=0)

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (C.ACTION_DIM,):
            raise ValueError(f"action must have shape ({C.ACTION_DIM},), got {action.shape}")
        bad = np.flatnonzero(~np.isfinite(action))
        if bad.size:
            raise SimulationUnstable(
                f"seed {self._seed}, step {self._t}: the action holds {bad.size} non-finite value(s) (NaN or Inf), "
                f"the first at index {bad[0]} ({action[bad[0]]}); the episode cannot be simulated"
            )
        self.data.ctrl[:16] = action_to_ctrl(action)
        before = [self.data.warning[w[0]].number for w in _INSTABILITY_WARNINGS]
        mujoco.mj_step(self.model, self.data, nstep=C.SUBSTEPS)
        # mj_step leaves positions-derived quantities (poses, contacts) one substep stale; recompute them so
        # images, contacts and rewards all describe the state we return (and re-rendering a saved state
        # gives exactly the same pixels).
        mujoco.mj_forward(self.model, self.data)
        self._check_stable(before)
        self._t += 1
        reward = self._staged_reward()
        self._max_reward = max(self._max_reward, reward)
        truncated = self._t >= C.EPISODE_STEPS
        return self._observation(), float(reward), False, truncated, self._info(reward)

    def render(self):
        return self.render_camera(C.TOP_CAMERA)

    def _check_stable(self, before: list[int]) -> None:
        """SimulationUnstable if MuJoCo flagged an instability since ``before`` (its warning counters)."""
        for (warning, quantity, index, undone), count in zip(_INSTABILITY_WARNINGS, before):
            stat = self.data.warning[warning]
            if stat.number > count:
                raise SimulationUnstable(
                    f"seed {self._seed}, step {self._t}: the simulation became unstable (MuJoCo's {warning.name}: "
                    f"NaN, Inf or huge value in {quantity} at {index} {stat.lastinfo}, and it {undone}); "
                    "the actions drove the robot beyond what can be simulated (weights or normalization "
                    "statistics that do not fit the task?), so the episode has no result"
                )

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------------------------------------------
    def render_camera(self, camera: str = C.TOP_CAMERA) -> np.ndarray:
        """The current state through the image pipeline: (H, W, 3) uint8."""
        if self._renderer is None:
            h, w = self.pipeline.render_size
            self._renderer = make_renderer(self.model, h, w)
            if not _OPEN_ENVS:
                atexit.unregister(_close_renderers)
                atexit.register(_close_renderers)
            _OPEN_ENVS.add(self)
        self._renderer.update_scene(self.data, camera=camera)
        return area_downsample(self._renderer.render(), self.pipeline.factor)

    def sim_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Full MuJoCo (qpos, qvel): enough to re-render or resume this exact state."""
        return self.data.qpos.copy(), self.data.qvel.copy()

    def set_sim_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        self.data.qpos[:] = qpos
        self.data.qvel[:] = 0.0 if qvel is None else qvel
        mujoco.mj_forward(self.model, self.data)

    def project_to_pixels(self, points: np.ndarray, camera: str = C.TOP_CAMERA) -> np.ndarray:
        """World points (N, 3) -> (N, 2) pixel coordinates (u right, v down) in the policy image."""
        cam = self.model.camera(camera).id
        rot = self.data.cam_xmat[cam].reshape(3, 3)
        local = (np.asarray(points, float) - self.data.cam_xpos[cam]) @ rot  # camera frame, looking along -z
        h, w = self.pipeline.image_size
        focal = (h / 2) / np.tan(np.deg2rad(self.model.cam_fovy[cam]) / 2)
        u = w / 2 + focal * local[:, 0] / -local[:, 2]
        v = h / 2 - focal * local[:, 1] / -local[:, 2]
        return np.stack([u, v], axis=1)

    @property
    def cube_pose(self) -> np.ndarray:
        """True cube pose (x, y, z, qw, qx, qy, qz): for the scripted expert and the state oracle."""
        return self.data.qpos[self._cube_qpos : self._cube_qpos + 7].copy()

    @property
    def distractors(self):
        return self._distractors

    @property
    def look(self) -> Look:
        """This episode's table, lights and camera (fields None: gym-aloha's)."""
        return self._look

    def robot_distractor_contacts(self) -> int:
        """Contacts between any robot geom and any distractor (physical mode diagnostics)."""
        if not self._compiled.distractor_geoms or self.data.ncon == 0:
            return 0
        pairs = self.data.contact.geom[: self.data.ncon]
        dis = np.isin(pairs, self._compiled.distractor_geoms)
        rob = np.isin(pairs, self._robot_geoms)
        return int(np.sum((dis[:, 0] & rob[:, 1]) | (dis[:, 1] & rob[:, 0])))

    # ------------------------------------------------------------------------------------------------------
    def _observation(self) -> dict:
        qpos, qvel = self.data.qpos, self.data.qvel
        obs = {"qpos": robot_qpos(qpos), "qvel": robot_qvel(qvel)}
        if self.cameras:
            obs["images"] = {cam: self.render_camera(cam) for cam in self.cameras}
        return obs

    def _staged_reward(self) -> int:
        """ACT's staged contact reward: 1 touch, 2 lift, 3 left touches, 4 left holds it off the table."""
        ncon = self.data.ncon
        if ncon == 0:
            return 0
        pairs = self.data.contact.geom[:ncon]
        with_cube = pairs[(pairs[:, 0] == self._cube_geom) | (pairs[:, 1] == self._cube_geom)]
        others = set(with_cube.ravel().tolist())
        touch_right = self._right_finger in others
        touch_left = self._left_finger in others
        on_table = self._table_geom in others
        reward = 0
        if touch_right:
            reward = 1
        if touch_right and not on_table:
            reward = 2
        if touch_left:
            reward = 3
        if touch_left and not on_table:
            reward = 4
        return reward

    def _info(self, reward: int) -> dict:
        return {
            "seed": self._seed,
            "t": self._t,
            "reward_stage": int(reward),
            "max_reward": int(self._max_reward),
            "touched": self._max_reward >= 1,
            "lifted": self._max_reward >= 2,
            "transferred": self._max_reward >= C.MAX_REWARD,
            "is_success": self._max_reward >= C.MAX_REWARD,
            "cube_pose": self.cube_pose,
        }


def robot_qpos(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo qpos -> the 14-vector of ACT (6 joints + normalized gripper, per arm)."""
    return np.concatenate(
        [qpos[0:6], [C.normalize_gripper(qpos[6])], qpos[8:14], [C.normalize_gripper(qpos[14])]]
    )


def robot_qvel(qvel: np.ndarray) -> np.ndarray:
    span = C.GRIPPER_POSITION_OPEN - C.GRIPPER_POSITION_CLOSE
    return np.concatenate([qvel[0:6], [qvel[6] / span], qvel[8:14], [qvel[14] / span]])


def action_to_ctrl(action: np.ndarray) -> np.ndarray:
    """14 ACT actions -> 16 MuJoCo position targets (the two fingers of a gripper mirror each other)."""
    left = C.unnormalize_gripper(action[6])
    right = C.unnormalize_gripper(action[13])
    return np.concatenate([action[0:6], [left, -left], action[7:13], [right, -right]])
