"""Scripted demonstrators for the robosuite tasks (Lift, PickPlaceCan, NutAssemblySquare).

Each demonstrator drives the ``OSC_POSE`` controller through operational-space waypoints with a
proportional law (``action = clip(gain * error / limit)``, the controller's limits being 0.05 m
and 0.5 rad per step), from robosuite's observation dict plus the task's fixed geometry (the
target bin, the peg):

* **Lift**: above the cube (gripper yawed onto a pair of faces), down, close, lift.
* **PickPlaceCan**: above the can, down, close, up over the bin wall, across to the can's
  bin, down, open, back up.
* **NutAssemblySquare**: above the outer part of the nut's handle (fingers across it), down,
  close (and grasp again if the fingers closed on nothing), up above the peg while turning
  the nut square to it with the handle sideways or towards the robot (a handle beyond the peg
  is out of the arm's reach), steered by the nut's own position, slid down the peg while
  centred, open, back up.

Demonstrations vary the way human ones do: each episode draws its own speed, heights, grasp
offsets, pauses and an intermediate via-point, and the actions carry smooth
(Ornstein-Uhlenbeck) noise. :func:`record_demos` rolls a demonstrator out and keeps the
successful episodes; the success rates it measures are in ``benchmarks/robosuite_demos.py``.
:func:`~torchrl_vfo.data.generation.build_scripted_demos` records them into the dataset store
as an expert set (the observations alone, the actions kept apart), the way
:func:`~torchrl_vfo.data.generation.build_expert_demos` does for the locomotion experts.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS, RobosuiteGymEnv, _low_dim

__all__ = [
    "ScriptedDemonstrator",
    "make_demonstrator",
    "record_demos",
]

_POS_LIMIT = 0.05  # OSC_POSE output limit, m per step
_ROT_LIMIT = 0.5  # rad per step
OPEN, CLOSE = -1.0, 1.0


# ------------------------------------------------------------------------- rotations (xyzw)
def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _axis_angle(r: np.ndarray) -> np.ndarray:
    """The rotation vector of the rotation matrix ``r``."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if angle > math.pi - 1e-4:  # near pi: axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1) / 2, 0, None))
        axis *= np.sign(np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) + 1e-12)
        return axis * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def _yaw(q: np.ndarray) -> float:
    r = _quat_to_mat(q)
    return math.atan2(r[1, 0], r[0, 0])


def _gap(obs: dict) -> float:
    """The opening of the Panda's fingers (m)."""
    qpos = np.asarray(obs["robot0_gripper_qpos"])
    return float(qpos[0] - qpos[1])


def _wrap(angle: float, period: float) -> float:
    """``angle`` modulo ``period``, in ``[-period / 2, period / 2)``."""
    return (angle + period / 2) % period - period / 2


# The gripper pointing straight down with its fingers closing along the world y axis
# (robosuite's Panda home pose, up to the joint noise): the hand body rotated by pi about x.
_DOWN = np.diag([1.0, -1.0, -1.0])


class ScriptedDemonstrator:
    """A waypoint demonstrator: ``reset(obs, rng)`` at the start of an episode, then
    ``action = demo(obs)`` at every step, with ``obs`` robosuite's observation dict
    (``info["obs"]`` of :class:`~torchrl_vfo.envs.robosuite.RobosuiteGymEnv`).

    Build it with :func:`make_demonstrator`. ``noise`` scales the per-episode action noise
    (0 gives a noiseless, still randomised, demonstrator).
    """

    def __init__(self, task: str, geometry: dict, *, noise: float = 1.0):
        if task not in ROBOSUITE_TASKS:
            raise ValueError(f"No scripted demonstrator for {task!r}: expected one of {ROBOSUITE_TASKS}.")
        self.task = task
        self.geometry = {k: np.asarray(v, dtype=np.float64) for k, v in geometry.items()}
        self.noise = float(noise)
        self._rng = np.random.default_rng(0)
        self._phases: list[Callable] = []

    # ----------------------------------------------------------------------------- episode
    def reset(self, obs: dict, rng: np.random.Generator | None = None) -> None:
        """Draws this episode's style (speed, heights, offsets, pauses, noise) and restarts."""
        if rng is not None:
            self._rng = rng
        rng = self._rng
        self.style = {
            "speed": rng.uniform(0.7, 1.0),
            "hover": rng.uniform(0.05, 0.11),
            "grasp_dz": rng.uniform(-0.006, 0.004),
            "grasp_dxy": rng.normal(0.0, 0.002, 2),
            "pause": int(rng.integers(3, 9)),
            "lift": rng.uniform(0.08, 0.18),
            "via": rng.normal(0.0, 0.03, 3),
            "sigma": self.noise * rng.uniform(0.02, 0.08),
            "theta": rng.uniform(0.1, 0.3),
            "release_dz": rng.uniform(0.0, 0.03),
        }
        self._ou = np.zeros(6)
        self._phase = 0
        self._count = 0
        self._hold = None
        self._trace = []
        self._path = []
        self._noise_gain = 1.0
        self._start = {k: np.array(v, dtype=np.float64) for k, v in obs.items() if np.ndim(v) == 1}
        self._plan(obs)

    def _plan(self, obs: dict) -> None:
        getattr(self, f"_plan_{self.task}")(obs)

    # ---------------------------------------------------------------------------- control
    def _move(self, obs, target, rot, gripper, *, tol=0.01, timeout=80, speed=None, fine=False):
        """Returns the action towards ``target`` (position) and ``rot`` (orientation matrix)
        and whether the waypoint is reached; ``fine`` moves are steadier (less noise), as a
        person slows down and steadies the hand near a grasp."""
        self._noise_gain = 0.25 if fine else 1.0
        eef = np.asarray(obs["robot0_eef_pos"])
        err = target - eef
        speed = self.style["speed"] if speed is None else speed
        pos = np.clip(err / _POS_LIMIT * 1.5, -1, 1) * speed
        norm = np.linalg.norm(pos)
        if norm > speed:
            pos *= speed / norm
        r = _quat_to_mat(np.asarray(obs["robot0_eef_quat"]))
        rot_err = _axis_angle(rot @ r.T)
        ori = np.clip(rot_err / _ROT_LIMIT * 1.5, -1, 1) * 0.8
        done = np.linalg.norm(err) < tol and np.linalg.norm(rot_err) < 0.15
        # blocked short of the target (a finger on the table or the object): stop pushing
        self._path.append(eef.copy())
        stalled = (len(self._path) > 6 and np.linalg.norm(err) < 3 * tol
                   and np.linalg.norm(self._path[-1] - self._path[-5]) < 0.002)
        return np.concatenate([pos, ori, [gripper]]), done or stalled or self._count >= timeout

    def _wait(self, obs, gripper, steps):
        eef = np.asarray(obs["robot0_eef_pos"])
        if self._hold is None:
            self._hold = eef.copy()
        action, _ = self._move(obs, self._hold, self._rot, gripper, tol=np.inf, fine=True)
        return action, self._count >= steps

    def __call__(self, obs: dict) -> np.ndarray:
        if self._phase >= len(self._phases):
            action, _ = self._wait(obs, OPEN, 0)
        else:
            self._goto = None
            action, done = self._phases[self._phase](obs)
            self._count += 1
            if done or self._goto is not None:
                self._trace.append(self._count)
                self._phase = self._phase + 1 if self._goto is None else self._goto
                self._count = 0
                self._hold = None
                self._path = []
        sigma, theta = self.style["sigma"], self.style["theta"]
        self._ou += theta * (-self._ou) + sigma * self._rng.normal(size=6)
        action = action.copy()
        action[:3] += self._noise_gain * self._ou[:3]
        action[3:6] += 0.3 * self._ou[3:]
        return np.clip(action, -1.0, 1.0)

    # -------------------------------------------------------------------------------- Lift
    def _plan_Lift(self, obs) -> None:
        s = self.style
        cube_yaw = _yaw(np.asarray(obs["cube_quat"]))
        self._rot = _rot_z(_wrap(cube_yaw, math.pi / 2)) @ _DOWN

        def cube(o):
            return np.asarray(o["cube_pos"])

        def above(o):
            return self._move(o, cube(o) + [0, 0, s["hover"]] + 0.3 * np.array([s["via"][0], s["via"][1], 0.0]),
                              self._rot, OPEN, tol=0.02)

        def over(o):
            return self._move(o, cube(o) + [*s["grasp_dxy"], s["hover"] * 0.6], self._rot, OPEN, tol=0.008, fine=True)

        def down(o):
            return self._move(o, cube(o) + [*s["grasp_dxy"], s["grasp_dz"]], self._rot, OPEN,
                              tol=0.006, speed=0.5 * s["speed"] + 0.1, fine=True)

        def grasp(o):
            return self._wait(o, CLOSE, s["pause"] + 4)

        def lift(o):
            target = self._start["robot0_eef_pos"].copy()
            target[:2] = np.asarray(o["robot0_eef_pos"])[:2]
            target[2] = cube(o)[2] + s["lift"]
            return self._move(o, target, self._rot, CLOSE, tol=0.01, timeout=200)

        self._phases = [above, over, down, grasp, lift, lambda o: self._wait(o, CLOSE, 10**6)]

    # ------------------------------------------------------------------------ PickPlaceCan
    def _plan_PickPlaceCan(self, obs) -> None:
        s = self.style
        # the can's bin is at the edge of the arm's reach: aim at its near half
        bin_xy = self.geometry["target_bin"][:2] + self._rng.uniform(-0.055, 0.0, 2)
        carry_z = self.geometry["target_bin"][2] + self._rng.uniform(0.14, 0.18)
        # over the wall between the bins high, then down into the far bin (at the edge of reach)
        high_z = self.geometry["target_bin"][2] + self._rng.uniform(0.19, 0.23)
        wall_y = self._rng.uniform(-0.02, 0.08)
        self._rot = _rot_z(self._rng.uniform(-0.3, 0.3)) @ _DOWN

        def can(o):
            return np.asarray(o["Can_pos"])

        def above(o):
            return self._move(o, can(o) + [0, 0, s["hover"] + 0.02], self._rot, OPEN, tol=0.02)

        def over(o):
            return self._move(o, can(o) + [*s["grasp_dxy"], 0.05], self._rot, OPEN, tol=0.008, fine=True)

        def down(o):
            return self._move(o, can(o) + [*s["grasp_dxy"], 0.005 + s["grasp_dz"]], self._rot, OPEN,
                              tol=0.007, speed=0.5 * s["speed"] + 0.1, fine=True)

        def grasp(o):
            return self._wait(o, CLOSE, s["pause"] + 4)

        def up(o):
            target = np.asarray(o["robot0_eef_pos"]).copy()
            target[2] = high_z
            action, _ = self._move(o, target + [s["via"][0], 0.5 * s["via"][1], 0], self._rot, CLOSE,
                                   tol=0.03, speed=1.0)
            return action, o["robot0_eef_pos"][2] > high_z - 0.03 or self._count >= 60

        def wall(o):
            target = np.array([0.5 * (bin_xy[0] + np.asarray(o["robot0_eef_pos"])[0]), wall_y, high_z])
            return self._move(o, target, self._rot, CLOSE, tol=0.03, speed=1.0)

        def across(o):
            target = np.array([*bin_xy, carry_z])
            return self._move(o, target, self._rot, CLOSE, tol=0.025, timeout=100, speed=1.0)

        def lower(o):
            z = self.geometry["target_bin"][2] + 0.09 + s["release_dz"]
            action, _ = self._move(o, np.array([*bin_xy, z]), self._rot, CLOSE, tol=0.015)
            return action, o["robot0_eef_pos"][2] < z + 0.01 or self._count >= 40

        def release(o):
            return self._wait(o, OPEN, s["pause"] + 2)

        def retract(o):
            target = np.asarray(o["robot0_eef_pos"]).copy()
            target[2] = carry_z + 0.05
            return self._move(o, target, self._rot, OPEN, tol=0.02, timeout=10**6)

        self._phases = [above, over, down, grasp, up, wall, across, lower, release, retract]

    # ------------------------------------------------------------------- NutAssemblySquare
    def _plan_NutAssemblySquare(self, obs) -> None:
        s = self.style
        peg = self.geometry["peg"]
        handle_offset = float(self.geometry["handle_offset"])
        nut_yaw = _yaw(np.asarray(obs["SquareNut_quat"]))
        # fingers across the handle (the handle runs along the nut's x axis)
        grip_yaw = _wrap(nut_yaw, math.pi)
        self._rot = _rot_z(grip_yaw) @ _DOWN
        # turn the nut square to the peg with its handle sideways or towards the robot (a
        # handle beyond the peg puts the gripper out of reach), by the smallest turn that
        # keeps the wrist within +-100 degrees of its home yaw
        options = []
        for final in (math.pi / 2, math.pi, -math.pi / 2):
            turn = _wrap(final - nut_yaw, 2 * math.pi)
            if abs(_wrap(grip_yaw + turn, 2 * math.pi)) <= math.radians(100):
                options.append((abs(turn), turn))
        turn = min(options)[1] if options else -_wrap(nut_yaw, math.pi / 2)
        self._carry_rot = _rot_z(grip_yaw + turn) @ _DOWN
        carry_z = peg[2] + self._rng.uniform(0.17, 0.22)
        s["handle_dx"] = self._rng.uniform(0.004, 0.012)
        self._regrasps = 0

        def handle(o):
            nut = np.asarray(o["SquareNut_pos"])
            yaw = _yaw(np.asarray(o["SquareNut_quat"]))
            # the outer part of the handle: clear of the nut's frame
            reach = handle_offset + s["handle_dx"]
            return nut + reach * np.array([math.cos(yaw), math.sin(yaw), 0.0])

        def above(o):
            return self._move(o, handle(o) + [0, 0, s["hover"] + 0.02], self._rot, OPEN, tol=0.015)

        def over(o):
            return self._move(o, handle(o) + [*(0.5 * s["grasp_dxy"]), 0.04], self._rot, OPEN, tol=0.006, fine=True)

        def down(o):
            return self._move(o, handle(o) + [*(0.5 * s["grasp_dxy"]), 0.0 + 0.5 * s["grasp_dz"]],
                              self._rot, OPEN, tol=0.005, speed=0.4 * s["speed"] + 0.1, fine=True)

        def grasp(o):
            return self._wait(o, CLOSE, s["pause"] + 5)

        def up(o):
            if self._count == 0 and _gap(o) < 0.01 and self._regrasps < 2:
                # the fingers closed on nothing: open and grasp again, as a person would
                self._goto = 0
                self._regrasps += 1
                return self._wait(o, OPEN, 0)
            target = np.asarray(o["robot0_eef_pos"]).copy()
            target[2] = carry_z
            return self._move(o, target, self._rot, CLOSE, tol=0.02)

        def steer(o, z):
            # move the gripper so that the nut's centre goes over the peg
            eef = np.asarray(o["robot0_eef_pos"])
            nut = np.asarray(o["SquareNut_pos"])
            target = eef + np.array([*(peg[:2] - nut[:2]), 0.0])
            target[2] = z
            return target

        def across(o):
            return self._move(o, steer(o, carry_z), self._carry_rot, CLOSE, tol=0.015, timeout=150)

        def align(o):
            action, _ = self._move(o, steer(o, carry_z), self._carry_rot, CLOSE, tol=0.004,
                                   speed=0.4, fine=True)
            nut = np.asarray(o["SquareNut_pos"])
            done = np.linalg.norm(nut[:2] - peg[:2]) < 0.004 or self._count >= 60
            return action, done

        def lower(o):
            # slide the nut down the peg while holding it, descending only while it is centred
            nut = np.asarray(o["SquareNut_pos"])
            eef = np.asarray(o["robot0_eef_pos"])
            goal = peg[2] + 0.05 + s["release_dz"]
            centred = np.linalg.norm(nut[:2] - peg[:2]) < 0.004
            target = steer(o, eef[2] + (goal - nut[2] if centred else 0.0))
            action, stalled = self._move(o, target, self._carry_rot, CLOSE, tol=0.004, speed=0.35,
                                         fine=True, timeout=80)
            return action, nut[2] < goal + 0.005 or (stalled and centred) or self._count >= 80

        def release(o):
            return self._wait(o, OPEN, s["pause"] + 2)

        def retract(o):
            target = np.asarray(o["robot0_eef_pos"]).copy()
            target[2] = carry_z + 0.05
            return self._move(o, target, self._carry_rot, OPEN, tol=0.02, timeout=10**6, speed=0.5)

        self._phases = [above, over, down, grasp, up, across, align, lower, release, retract]


def make_demonstrator(env, *, noise: float = 1.0) -> ScriptedDemonstrator:
    """The :class:`ScriptedDemonstrator` of a robosuite env (a
    :class:`~torchrl_vfo.envs.robosuite.RobosuiteGymEnv`, a
    :class:`~torchrl_vfo.envs.robosuite.RobosuiteWrapper` or a raw robosuite env), with the
    task's fixed geometry (target bin, peg) read from its simulation.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite import RobosuiteGymEnv
        >>> from torchrl_vfo.envs.robosuite_demos import make_demonstrator
        >>> env = RobosuiteGymEnv("Lift")
        >>> demo = make_demonstrator(env)
        >>> obs, info = env.reset(seed=0)
        >>> demo.reset(info["obs"])
        >>> demo(info["obs"]).shape
        (7,)
    """
    raw = getattr(env, "env", None) if isinstance(env, RobosuiteGymEnv) else getattr(env, "_env", env)
    name = type(raw).__name__
    geometry = {}
    if name == "PickPlaceCan":
        geometry["target_bin"] = raw.target_bin_placements[raw.object_to_id["can"]]
    elif name == "NutAssemblySquare":
        import mujoco

        model = raw.sim.model._model
        geometry["peg"] = np.array(raw.sim.data.body_xpos[raw.peg1_body_id])
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "SquareNut_handle_site")
        geometry["handle_offset"] = float(np.linalg.norm(model.site_pos[site][:2]))
    return ScriptedDemonstrator(name, geometry, noise=noise)


def record_demos(
    task: str,
    num_episodes: int,
    *,
    seed: int = 0,
    only_successful: bool = True,
    max_attempts: int | None = None,
    noise: float = 1.0,
    env: RobosuiteGymEnv | None = None,
    progress: bool = False,
    image_keys=(),
) -> tuple[TensorDict, dict]:
    """Rolls the scripted demonstrator of ``task`` out and returns its demonstrations as a flat
    TED ``TensorDict`` (``observation``, ``action``, ``episode``, ``step``, ``("next",
    "observation" | "reward" | "terminated" | "truncated" | "done" | "success")``) with the
    individual low-dimensional keys too (``object``, ``robot0_eef_pos``, ...), and a summary.

    With ``image_keys`` (robomimic's ``"<camera>_image"`` names, e.g.
    :data:`~torchrl_vfo.envs.robosuite.IMAGE_KEYS`) the cameras are rendered at every step and
    kept as ``uint8`` ``[N, 84, 84, 3]`` under each key and ``("next", key)``; the demonstrator
    itself reads the low-dimensional state only, so the episodes are those recorded without
    images. A given ``env`` renders its own ``image_keys``.

    Attempt ``i`` is reset with seed ``seed + i``. With ``only_successful`` (default) the
    failed attempts are dropped and attempts go on until ``num_episodes`` successes (at most
    ``max_attempts``, default ``3 * num_episodes + 10``); episodes are renumbered from 0.

    Returns:
        ``(data, summary)``, the summary holding ``attempts``, ``successes``,
        ``success_rate``, ``attempt_seeds`` (the seed of each kept episode) and
        ``episode_lengths``.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite_demos import record_demos
        >>> data, summary = record_demos("Lift", 1, seed=0)
        >>> summary["successes"], bool(data["next", "terminated"][-1])
        (1, True)
    """
    own = env is None
    if not own and image_keys and tuple(image_keys) != env.image_keys:
        raise ValueError(f"image_keys={list(image_keys)} but the given env renders {list(env.image_keys)}: "
                         "build the env with those image_keys, or pass none.")
    env = RobosuiteGymEnv(task, image_keys=image_keys) if own else env
    demo = make_demonstrator(env, noise=noise)
    max_attempts = 3 * num_episodes + 10 if max_attempts is None else max_attempts
    episodes, seeds, attempts, successes = [], [], 0, 0
    pbar = None
    if progress:
        import tqdm

        pbar = tqdm.tqdm(total=num_episodes, desc=f"{task} demos", leave=False)
    try:
        while len(episodes) < num_episodes and attempts < max_attempts:
            episode_seed = seed + attempts
            attempts += 1
            episode, success = _run_episode(env, demo, episode_seed)
            successes += success
            if success or not only_successful:
                episodes.append(episode)
                seeds.append(episode_seed)
                if pbar is not None:
                    pbar.update(1)
    finally:
        if pbar is not None:
            pbar.close()
        if own:
            env.close()
    if not episodes:
        raise RuntimeError(f"The {task} demonstrator succeeded in none of {attempts} attempts.")
    summary = {
        "task": task,
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts,
        "attempt_seeds": seeds,
        "episode_lengths": [len(e["action"]) for e in episodes],
    }
    return _to_ted(episodes), summary


_TED_KEYS = ("observation", "action", "episode", "step", ("next", "observation"), ("next", "reward"),
             ("next", "terminated"), ("next", "truncated"), ("next", "done"))


def rollout_scripted(
    task: str,
    policy=None,
    num_episodes: int = 1,
    *,
    num_envs: int = 1,
    seed: int = 0,
    exploration: str = "scripted",
    noise: float = 1.0,
    image_keys=(),
    env: RobosuiteGymEnv | None = None,
) -> tuple[TensorDict, list[float]]:
    """``num_episodes`` episodes of the scripted demonstrator, every attempt kept (failures
    included), with the signature of :func:`~torchrl_vfo.data.rollout.rollout_episodes`, so
    that :func:`~torchrl_vfo.data.generation.rollout_into` can build a dataset of them: the
    expert half of a robosuite bimodal mixture (:func:`~torchrl_vfo.data.sibench.build_rollouts`).

    Episode ``i`` is reset with seed ``seed + i``. ``policy``, ``num_envs`` and ``exploration``
    are ignored (one env, the demonstrator's own noise ``noise``). Returns the flat TED
    transitions with the keys of a policy rollout (``observation``, ``action``, ``episode``,
    ``step``, ``("next", "observation" | "reward" | "terminated" | "truncated" | "done")``) and
    the episode returns (the successes, 0 or 1); with ``image_keys``, also the camera images
    under each key and ``("next", key)``, ``uint8`` (as :func:`record_demos` records them). A
    given ``env`` is stepped instead of a new one.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite_demos import rollout_scripted
        >>> data, returns = rollout_scripted("Lift", None, 1, seed=0)
        >>> returns, int(data["episode"].max())
        ([1.0], 0)
    """
    data, _ = record_demos(task, num_episodes, seed=seed, only_successful=False, max_attempts=num_episodes,
                           noise=noise, image_keys=image_keys, env=env)
    returns = [float(data["next", "reward"][data["episode"] == e].sum()) for e in range(num_episodes)]
    images = tuple(env.image_keys if env is not None else image_keys)
    return data.select(*_TED_KEYS, *images, *(("next", k) for k in images)), returns


def _run_episode(env: RobosuiteGymEnv, demo: ScriptedDemonstrator, seed: int) -> tuple[dict, bool]:
    obs, info = env.reset(seed=seed)
    demo.reset(info["obs"], np.random.default_rng(seed))
    raw = info["obs"]
    keys = env.low_dim_keys
    rows = {k: [] for k in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "success")}
    parts = {k: [] for k in keys}
    next_parts = {k: [] for k in keys}
    images = info.get("images", {})
    frames = {k: [] for k in images}
    next_frames = {k: [] for k in images}
    low = _low_dim(raw, keys)
    success = False
    while True:
        # stepped as stored (float32): a replay of the recorded actions is the recorded episode
        action = np.asarray(demo(raw), dtype=np.float32).astype(np.float64)
        next_obs, reward, term, trunc, info = env.step(action)
        next_low = _low_dim(info["obs"], keys)
        rows["obs"].append(obs)
        rows["action"].append(action.astype(np.float32))
        rows["reward"].append(reward)
        rows["next_obs"].append(next_obs)
        rows["terminated"].append(term)
        rows["truncated"].append(trunc)
        rows["success"].append(info["success"])
        for k in keys:
            parts[k].append(low[k])
            next_parts[k].append(next_low[k])
        next_images = info.get("images", {})
        for k in frames:
            frames[k].append(images[k])
            next_frames[k].append(next_images[k])
        success = success or info["success"]
        obs, raw, low, images = next_obs, info["obs"], next_low, next_images
        if term or trunc:
            break
    episode = {k: np.asarray(v) for k, v in rows.items()}
    episode.update({("low", k): np.stack(v) for k, v in parts.items()})
    episode.update({("next_low", k): np.stack(v) for k, v in next_parts.items()})
    episode.update({("image", k): np.stack(v) for k, v in frames.items()})
    episode.update({("next_image", k): np.stack(v) for k, v in next_frames.items()})
    return episode, bool(success)


def _to_ted(episodes: list[dict]) -> TensorDict:
    def cat(name, dtype=None):
        return torch.from_numpy(np.concatenate([np.asarray(e[name], dtype=dtype) for e in episodes]))

    lengths = [len(e["action"]) for e in episodes]
    n = sum(lengths)
    term = cat("terminated", bool).unsqueeze(-1)
    trunc = cat("truncated", bool).unsqueeze(-1)
    data = {
        "observation": cat("obs", np.float32),
        "action": cat("action", np.float32),
        "episode": torch.repeat_interleave(torch.arange(len(episodes)), torch.tensor(lengths)),
        "step": torch.cat([torch.arange(length) for length in lengths]),
        ("next", "observation"): cat("next_obs", np.float32),
        ("next", "reward"): cat("reward", np.float32).unsqueeze(-1),
        ("next", "terminated"): term,
        ("next", "truncated"): trunc,
        ("next", "done"): term | trunc,
        ("next", "success"): cat("success", bool).unsqueeze(-1),
    }
    for key in [k[1] for k in episodes[0] if isinstance(k, tuple) and k[0] == "low"]:
        data[key] = cat(("low", key), np.float32)
        data["next", key] = cat(("next_low", key), np.float32)
    for key in [k[1] for k in episodes[0] if isinstance(k, tuple) and k[0] == "image"]:
        data[key] = cat(("image", key))  # uint8, as rendered
        data["next", key] = cat(("next_image", key))
    return TensorDict(data, batch_size=[n])
