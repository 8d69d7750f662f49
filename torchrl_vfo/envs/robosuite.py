"""robosuite manipulation tasks as TorchRL environments, set up the way robomimic sets them up.

The three tasks of the VfO paper's robomimic experiments (Bloesch et al., 2025, Section 5,
https://arxiv.org/abs/2507.06701: "Lift, PickPlaceCan, and NutAssembly", 200 human
demonstrations each, i.e. robomimic's *proficient-human* (PH) datasets):

============  =====================  =======  ==========================================
task          robosuite env name     horizon  ``observation`` (``object`` + proprio)
============  =====================  =======  ==========================================
Lift          ``Lift``               400      19 = 10 + 3 + 4 + 2
Can           ``PickPlaceCan``       400      23 = 14 + 3 + 4 + 2
Square        ``NutAssemblySquare``  400      23 = 14 + 3 + 4 + 2
============  =====================  =======  ==========================================

Sources of the settings (robomimic, https://github.com/ARISE-Initiative/robomimic):

* **NutAssembly** is robomimic's *Square* task, robosuite's ``NutAssemblySquare`` (the square
  nut only, one peg): the ``env_name`` the robomimic square datasets record in their
  ``env_args``.
* **Controller**: ``OSC_POSE`` with robosuite's default gains (kp 150, damping ratio 1,
  output limits 0.05 m / 0.5 rad per step, delta input in the base frame), the controller the
  robomimic datasets were recorded with; Panda robot; ``control_freq=20``.
* **Horizon**: 400 steps, robomimic's evaluation rollout horizon for the PH datasets of lift,
  can and square (``robomimic/__init__.py``; the multi-human datasets use 500). Reaching it is a
  **truncation**, never a termination: robosuite's own ``GymWrapper`` reports the horizon as
  ``terminated``, which would make a value function bootstrap zero from a state that is not
  terminal. Here robosuite runs with ``ignore_done=True`` (as robomimic's ``EnvRobosuite``
  does) and the wrapper counts the steps itself.
* **Success terminates** (``terminate_on_success=True``): robomimic ends evaluation rollouts
  at the first success (``experiment.rollout.terminate_on_success = True`` in its base config)
  and marks success states ``done`` in its datasets (``dataset_states_to_obs.py
  --done_mode 2``). The reward is robosuite's sparse reward (1 on success, else 0, with
  ``reward_shaping=False``); a ``"success"`` entry is written at every step.
* **Observations**: robomimic's low-dimensional keys, ``object`` (robosuite's
  ``object-state``: the object's pose and its pose relative to the gripper, in the installed
  robosuite's order) and the proprioception ``robot0_eef_pos`` (3), ``robot0_eef_quat`` (4,
  ``xyzw``), ``robot0_gripper_qpos`` (2). Each is an entry of its own, and they are
  concatenated into ``"observation"`` in the fixed order :data:`LOW_DIM_KEYS` (sorted by name,
  which is also the order :func:`~torchrl_vfo.data.interop.read_robomimic` concatenates them
  in, so a robomimic HDF5 file read with ``obs_keys=LOW_DIM_KEYS`` lines up with this env).
  All float32.
* **Images** (``from_pixels=True`` or ``image_keys``): robomimic's cameras ``agentview`` and
  ``robot0_eye_in_hand`` at 84x84, as ``uint8`` ``[H, W, 3]`` under robomimic's names
  (``agentview_image``, ``robot0_eye_in_hand_image``), flipped upright as robomimic does
  (MuJoCo renders bottom-up); with ``from_pixels=True`` the first camera is also the root
  ``"pixels"`` entry, TorchRL's pixel convention (HWC ``uint8``, as ``GymEnv(from_pixels=True)``
  writes it; :class:`~torchrl.envs.ToTensorImage` makes it CHW float). Rendering is offscreen:
  robosuite picks EGL on Linux itself (it sets ``MUJOCO_GL=egl`` unless ``MUJOCO_GL`` is
  ``osmesa`` or ``glx``), which needs ``libEGL`` (Debian: ``libegl1``) and works without a
  display or a GPU; ``MUJOCO_GL=osmesa`` (``libosmesa6``) is the software fallback.

**Seeding.** robosuite 1.5.1 draws the initial object placement
(``UniformRandomSampler``) and the robot's initial joint noise from numpy's *global* RNG (its
``seed`` argument only seeds ``env.rng``, which the samplers never read). Each env here keeps a
private ``numpy.random.RandomState``, seeded by :meth:`~torchrl.envs.EnvBase.set_seed`, and
swaps it in for numpy's global state around every robosuite ``reset`` and ``step``
(:func:`_private_numpy_rng`): episodes are reproducible from the seed, independent of other envs
in the same process, and the caller's global numpy stream is left untouched. robosuite also
draws part of the model from the global RNG when it builds it (Lift's cube size, fixed for the
env's life without ``hard_reset``): envs are built under a private stream of fixed seed, so every
env of a task has the same model and an episode does not depend on which env runs it.

:class:`RobosuiteGymEnv` is the same environment behind the gymnasium API (flat float32
``observation`` vector, ``terminated``/``truncated`` as above, ``info["success"]``), which is
what the batched rollout builder (:mod:`torchrl_vfo.data.rollout`) steps; it is what
:func:`~torchrl_vfo.envs.make_gym_factory` builds for a robosuite task.

robosuite is an optional dependency (``pip install robosuite==1.5.1``, with ``mujoco<3.10``);
this module imports it only when an environment is built.
"""
from __future__ import annotations

import importlib.util
import inspect
import sys
import threading
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.common import _EnvWrapper
from torchrl.envs.utils import _classproperty

_has_robosuite = importlib.util.find_spec("robosuite") is not None

__all__ = [
    "IMAGE_KEYS",
    "LOW_DIM_KEYS",
    "ROBOSUITE_TASKS",
    "RobosuiteEnv",
    "RobosuiteGymEnv",
    "RobosuiteWrapper",
    "image_tag",
    "robosuite_make_kwargs",
    "robosuite_task",
]

# robomimic's low-dimensional observation keys, in the order they are concatenated.
LOW_DIM_KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
# robomimic's image observation keys (camera name + "_image").
IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


@dataclass(frozen=True)
class RobosuiteTask:
    """Static facts about a robosuite task, as robomimic sets it up."""

    name: str
    robomimic_name: str
    object_dim: int
    horizon: int = 400
    action_dim: int = 7

    @property
    def obs_dim(self) -> int:
        return self.object_dim + 3 + 4 + 2


_TASKS = {
    "Lift": RobosuiteTask("Lift", "lift", object_dim=10),
    "PickPlaceCan": RobosuiteTask("PickPlaceCan", "can", object_dim=14),
    "NutAssemblySquare": RobosuiteTask("NutAssemblySquare", "square", object_dim=14),
}
ROBOSUITE_TASKS = tuple(_TASKS)


def robosuite_task(name: str) -> RobosuiteTask:
    """The :class:`RobosuiteTask` of ``name`` (one of :data:`ROBOSUITE_TASKS`).

    Examples:
        >>> from torchrl_vfo.envs.robosuite import robosuite_task
        >>> robosuite_task("Lift").obs_dim, robosuite_task("NutAssemblySquare").horizon
        (19, 400)
    """
    if name not in _TASKS:
        raise ValueError(f"Unknown robosuite task {name!r}: expected one of {', '.join(_TASKS)}.")
    return _TASKS[name]


def _require_robosuite():
    if not _has_robosuite:
        raise ImportError(
            "robosuite is not installed: pip install 'robosuite==1.5.1' 'mujoco>=3.1,<3.10' "
            "(robosuite 1.5.1 needs mujoco < 3.10)."
        )
    import logging

    if "robosuite" not in sys.modules:
        # robosuite's import warns about optional parts this package never uses (a private
        # macro file, robosuite_models, the mink IK of the GR1 robot)
        previous = logging.root.manager.disable
        logging.disable(logging.WARNING)
        try:
            import robosuite
        finally:
            logging.disable(previous)
    import robosuite

    # robosuite logs a page of warnings per env about controller parts the Panda lacks
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return robosuite


def robosuite_make_kwargs(
    *,
    robots: str = "Panda",
    control_freq: int = 20,
    cameras: Sequence[str] = (),
    camera_size: int = 84,
    reward_shaping: bool = False,
    hard_reset: bool = False,
) -> dict:
    """The keyword arguments of ``robosuite.make`` (all but the env name) that this project's
    robosuite envs are built with: robomimic's settings (the Panda arm with robosuite 1.5's
    ``"BASIC"`` composite controller, OSC_POSE on the arm; 20 Hz; object observations; the
    sparse reward), ``ignore_done`` (the wrappers handle the horizon) and, with ``cameras``,
    offscreen rendering at ``camera_size``. JSON-serialisable: it is what a robomimic file's
    ``env_args["env_kwargs"]`` holds (:func:`~torchrl_vfo.data.interop.write_robomimic`), so that
    robomimic rebuilds the same env from the file.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite import robosuite_make_kwargs
        >>> kw = robosuite_make_kwargs(cameras=["agentview"])
        >>> kw["robots"], kw["control_freq"], kw["camera_names"], kw["ignore_done"]
        ('Panda', 20, ['agentview'], True)
    """
    _require_robosuite()
    from robosuite.controllers import load_composite_controller_config

    # robosuite 1.5's "BASIC" composite controller: OSC_POSE on the arm (robomimic's controller)
    controller = load_composite_controller_config(controller="BASIC", robot=robots)
    kwargs = dict(
        robots=robots,
        controller_configs=controller,
        has_renderer=False,
        has_offscreen_renderer=bool(cameras),
        use_camera_obs=bool(cameras),
        use_object_obs=True,
        reward_shaping=reward_shaping,
        control_freq=control_freq,
        ignore_done=True,
        hard_reset=hard_reset,
    )
    if cameras:
        kwargs.update(camera_names=list(cameras), camera_heights=camera_size,
                      camera_widths=camera_size, camera_depths=False)
    return kwargs


# robosuite_make_kwargs' own keywords (the rest of _make_robosuite's go to robosuite.make)
_MAKE_KEYWORDS = tuple(inspect.signature(robosuite_make_kwargs).parameters)


def _make_robosuite(env_name: str, **env_kwargs):
    """``robosuite.make(env_name)`` with :func:`robosuite_make_kwargs`' settings (its keywords
    taken from ``env_kwargs``; the others are ``robosuite.make``'s, over those settings)."""
    robosuite = _require_robosuite()
    if env_name not in robosuite.ALL_ENVIRONMENTS:
        raise ValueError(
            f"Unknown robosuite environment {env_name!r}; robosuite {robosuite.__version__} has "
            f"{', '.join(sorted(robosuite.ALL_ENVIRONMENTS))} (the paper's tasks: "
            f"{', '.join(ROBOSUITE_TASKS)})."
        )
    own = {k: env_kwargs.pop(k) for k in _MAKE_KEYWORDS if k in env_kwargs}
    cameras = own.get("cameras", ())
    kwargs = {**robosuite_make_kwargs(**own), **env_kwargs}
    try:
        # robosuite draws parts of the model from numpy's global RNG when it builds it (Lift's
        # cube size): a fixed private stream makes every env of a task the same model, whatever
        # the caller's stream, which it leaves untouched
        with _private_numpy_rng(np.random.RandomState(0)):
            return robosuite.make(env_name, **kwargs)
    except ValueError as err:
        if not cameras:
            raise
        # robosuite only says that "<camera>_image" has an invalid sensor: name the camera
        plain = {k: v for k, v in kwargs.items() if not k.startswith("camera_")}
        plain.update(has_offscreen_renderer=False, use_camera_obs=False)
        with _private_numpy_rng(np.random.RandomState(0)):
            probe = robosuite.make(env_name, **plain)
        available = tuple(probe.sim.model.camera_names)
        probe.close()
        unknown = [c for c in cameras if c not in available]
        if not unknown:
            raise
        raise ValueError(
            f"Unknown camera image key(s) {[f'{c}_image' for c in unknown]} for {env_name}: its "
            f"cameras give {', '.join(f'{c}_image' for c in available)}."
        ) from err


# numpy's global RNG is process-wide: envs stepped from several threads (TorchRL's
# AsyncEnvPool uses threads by default) must not swap it at the same time
_GLOBAL_RNG_LOCK = threading.RLock()


@contextmanager
def _private_numpy_rng(state: np.random.RandomState):
    """Runs the block with numpy's global RNG set to ``state``'s, then stores the advanced
    state back into ``state`` and restores the global one. Thread-safe: the swap is held
    under one process-wide lock."""
    with _GLOBAL_RNG_LOCK:
        outer = np.random.get_state()
        np.random.set_state(state.get_state())
        try:
            yield
        finally:
            state.set_state(np.random.get_state())
            np.random.set_state(outer)


def _seeded_rng(seed: int) -> np.random.RandomState:
    # numpy takes seeds in [0, 2**32); TorchRL and gymnasium take any int. Seeds already in
    # range keep their stream.
    return np.random.RandomState(int(seed) % 2**32)


def image_tag(image_keys: Sequence[str]) -> str:
    """The suffix that tells an image dataset's directory from the low-dimensional one's:
    ``""`` without images, else ``"_images-"`` and the cameras joined by ``"-"``.

    Examples:
        >>> from torchrl_vfo.envs.robosuite import IMAGE_KEYS, image_tag
        >>> image_tag(()), image_tag(IMAGE_KEYS)
        ('', '_images-agentview-robot0_eye_in_hand')
    """
    return "_images-" + "-".join(_cameras(image_keys)) if image_keys else ""


def _cameras(image_keys: Sequence[str]) -> list[str]:
    cameras = []
    for key in image_keys:
        if not key.endswith("_image"):
            raise ValueError(f"Image keys are robomimic's '<camera>_image' names, got {key!r}.")
        cameras.append(key[: -len("_image")])
    return cameras


def _low_dim(obs: dict, keys: Sequence[str]) -> dict[str, np.ndarray]:
    out = {}
    for key in keys:
        source = "object-state" if key == "object" else key
        if source not in obs:
            raise KeyError(f"robosuite returned no observation {source!r} (for {key!r}).")
        out[key] = np.asarray(obs[source], dtype=np.float32).reshape(-1)
    return out


def _image(obs: dict, key: str, flip: bool) -> np.ndarray:
    image = obs[key]
    return np.ascontiguousarray(image[::-1] if flip else image)


def _checked_settings(max_episode_steps, low_dim_keys) -> tuple[int, tuple[str, ...]]:
    """The horizon and low-dimensional keys of :class:`RobosuiteWrapper` and
    :class:`RobosuiteGymEnv`, refused by name when they cannot give an episode or an observation."""
    if max_episode_steps is None or int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}.")
    if isinstance(low_dim_keys, str) or not tuple(low_dim_keys):
        raise ValueError(f"low_dim_keys must be a non-empty sequence of robosuite observable names, got "
                         f"{low_dim_keys!r}.")
    return int(max_episode_steps), tuple(low_dim_keys)


def _flip_images(flip_images: bool | None) -> bool:
    """``None``: flip iff robosuite renders bottom-up (``robosuite.macros.IMAGE_CONVENTION`` is
    ``"opengl"``, its default; ``"opencv"`` renders upright already)."""
    if flip_images is not None:
        return bool(flip_images)
    from robosuite import macros

    return macros.IMAGE_CONVENTION == "opengl"


class RobosuiteWrapper(_EnvWrapper):
    """A robosuite environment as a TorchRL environment.

    GitHub: https://github.com/ARISE-Initiative/robosuite

    Paper: https://arxiv.org/abs/2009.12293 (robosuite: A Modular Simulation Framework and
    Benchmark for Robot Learning, Zhu et al., 2020)

    Wraps an environment made with ``robosuite.make(...)`` (which must have
    ``use_object_obs=True``, and ``use_camera_obs=True`` with the cameras of ``image_keys`` if
    images are asked for). The TensorDict schema follows robomimic: one float32 entry per
    low-dimensional key (``"object"`` is robosuite's ``"object-state"``), their concatenation
    ``"observation"`` (in the order of ``low_dim_keys``), optional ``uint8`` ``[H, W, 3]``
    images, a boolean ``"success"``, robosuite's reward, and ``done``/``terminated``/``truncated``:
    success terminates (if ``terminate_on_success``), the horizon ``max_episode_steps``
    truncates. See :mod:`torchrl_vfo.envs.robosuite` for the sources of these choices and for how
    seeding works.

    Args:
        env (robosuite env): the environment to wrap, ideally built with ``ignore_done=True``
            (the wrapper handles the horizon itself).

    Keyword Args:
        low_dim_keys (sequence of str): the low-dimensional entries and the order of their
            concatenation into ``"observation"``. Defaults to :data:`LOW_DIM_KEYS`.
        image_keys (sequence of str): camera images to expose (robomimic names,
            ``"<camera>_image"``). Defaults to none, or ``("agentview_image",)`` with
            ``from_pixels=True``.
        from_pixels (bool): also expose the first image as the root ``"pixels"`` entry (HWC
            ``uint8``, TorchRL's pixel convention). Defaults to ``False``.
        flip_images (bool, optional): flip images upright, as robomimic does. Defaults to
            ``None``: flip when robosuite renders them bottom-up (its default
            ``macros.IMAGE_CONVENTION = "opengl"``), not under ``"opencv"``.
        max_episode_steps (int): the horizon, a truncation. Defaults to 400.
        terminate_on_success (bool): end the episode (``terminated``) at the first success.
            Defaults to ``True`` (robomimic's convention).
        device (torch.device, optional): device of the output tensordicts.

    Examples:
        >>> import pytest
        >>> robosuite = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite import RobosuiteWrapper
        >>> raw = robosuite.make("Lift", robots="Panda", has_renderer=False,
        ...                      has_offscreen_renderer=False, use_camera_obs=False, ignore_done=True)
        >>> env = RobosuiteWrapper(raw, max_episode_steps=5)
        >>> td = env.rollout(10)
        >>> td["next", "observation"].shape, bool(td["next", "truncated"][-1])
        (torch.Size([5, 19]), True)
        >>> env.close()
    """

    git_url = "https://github.com/ARISE-Initiative/robosuite"
    libname = "robosuite"

    @property
    def lib(self):
        return _require_robosuite()

    @_classproperty
    def available_envs(cls):
        if not _has_robosuite:
            return []
        import robosuite

        return sorted(robosuite.ALL_ENVIRONMENTS)

    def __init__(
        self,
        env=None,
        *,
        low_dim_keys: Sequence[str] = LOW_DIM_KEYS,
        image_keys: Sequence[str] | None = None,
        from_pixels: bool = False,
        flip_images: bool | None = None,
        max_episode_steps: int = 400,
        terminate_on_success: bool = True,
        **kwargs,
    ):
        if env is not None:
            kwargs["env"] = env
        if image_keys is None:
            image_keys = (IMAGE_KEYS[0],) if from_pixels else ()
        if from_pixels and not image_keys:
            raise ValueError("from_pixels=True needs at least one image key.")
        self.max_episode_steps, self.low_dim_keys = _checked_settings(max_episode_steps, low_dim_keys)
        _cameras(image_keys)
        self.image_keys = tuple(image_keys)
        self.from_pixels = bool(from_pixels)
        self.flip_images = _flip_images(flip_images)
        self.terminate_on_success = bool(terminate_on_success)
        self._np_rng = np.random.RandomState()
        self._elapsed = 0
        super().__init__(**kwargs)

    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("Could not find environment key 'env' in kwargs.")
        env = kwargs["env"]
        if not all(hasattr(env, name) for name in ("reset", "step", "action_spec", "_get_observations")):
            raise TypeError(
                f"RobosuiteWrapper wraps a robosuite environment (robosuite.make(...)), got "
                f"{type(env).__name__}{' ' + repr(env) if isinstance(env, str) else ''}; "
                "RobosuiteEnv(env_name) builds one from its name."
            )

    def _build_env(self, env):
        return env

    def _init_env(self) -> None:
        pass

    def _raw_reset(self) -> dict:
        with _private_numpy_rng(self._np_rng):
            self._env.reset()
            # robosuite's reset returns stale relative-pose observables (zeros): refresh them
            return self._env._get_observations(force_update=True)

    def _make_specs(self, env) -> None:
        try:
            self._make_specs_of(env)
        except BaseException:
            # EnvBase only closes an env whose construction finished: free robosuite's
            # simulation and renderer here
            env.close()
            raise

    def _make_specs_of(self, env) -> None:
        obs = self._raw_reset()
        low, high = env.action_spec
        low_dim = _low_dim(obs, self.low_dim_keys)
        missing = [k for k in self.image_keys if k not in obs]
        if missing:
            raise KeyError(
                f"The robosuite env renders no {missing}: build it with use_camera_obs=True and "
                f"camera_names={_cameras(missing)}."
            )
        spec = Composite(
            {key: Unbounded(shape=value.shape, dtype=torch.float32, device=self.device)
             for key, value in low_dim.items()},
            shape=(),
        )
        spec["observation"] = Unbounded(
            shape=(sum(v.size for v in low_dim.values()),), dtype=torch.float32, device=self.device
        )
        for key in self.image_keys:
            shape = _image(obs, key, False).shape
            spec[key] = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=self.device)
        if self.from_pixels:
            spec["pixels"] = spec[self.image_keys[0]].clone()
        spec["success"] = Categorical(2, dtype=torch.bool, shape=(1,), device=self.device)
        self.observation_spec = spec
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32),
            high=torch.as_tensor(high, dtype=torch.float32),
            shape=(len(low),),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )

    def _set_seed(self, seed: int | None) -> None:
        # like TorchRL's other wrappers, no seed leaves the current stream alone
        if seed is not None:
            self._np_rng = _seeded_rng(seed)

    def _read_obs(self, obs: dict, success: bool) -> TensorDict:
        low_dim = _low_dim(obs, self.low_dim_keys)
        out = {key: torch.from_numpy(value) for key, value in low_dim.items()}
        out["observation"] = torch.from_numpy(np.concatenate(list(low_dim.values())))
        for key in self.image_keys:
            out[key] = torch.from_numpy(_image(obs, key, self.flip_images))
        if self.from_pixels:
            out["pixels"] = out[self.image_keys[0]]
        out["success"] = torch.tensor([success], dtype=torch.bool)
        return TensorDict(out, batch_size=[], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        obs = self._raw_reset()
        self._elapsed = 0
        out = self._read_obs(obs, bool(self._env._check_success()))
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key).detach().cpu().numpy().astype(np.float64)
        with _private_numpy_rng(self._np_rng):
            obs, reward, env_done, _ = self._env.step(action)
        self._elapsed += 1
        success = bool(self._env._check_success())
        terminated = success and self.terminate_on_success
        # robosuite's own done (its horizon, when built without ignore_done) is a time limit
        truncated = (self._elapsed >= self.max_episode_steps or bool(env_done)) and not terminated
        out = self._read_obs(obs, success)
        out["reward"] = torch.tensor([reward], dtype=torch.float32)
        out["terminated"] = torch.tensor([terminated])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([terminated or truncated])
        return out

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}(env={type(self._env).__name__}, "
                f"batch_size={self.batch_size}, device={self.device})")


class RobosuiteEnv(RobosuiteWrapper):
    """A robosuite task built the way robomimic builds it (Panda, ``OSC_POSE``, 20 Hz, sparse
    reward, robomimic's horizon), as a TorchRL environment.

    See :mod:`torchrl_vfo.envs.robosuite` for the sources of the settings and
    :class:`RobosuiteWrapper` for the TensorDict schema.

    .. note::
        One env hosts one MuJoCo simulation (about 100 steps/s on one CPU core with
        low-dimensional observations). For parallel collection use
        ``ParallelEnv(n, functools.partial(RobosuiteEnv, "Lift"))``, which spawns worker
        processes: a script that builds it must guard its entry point with
        ``if __name__ == "__main__":``.

    Args:
        env_name (str): a robosuite environment name; the tasks of the paper are
            :data:`ROBOSUITE_TASKS` (``"Lift"``, ``"PickPlaceCan"``, ``"NutAssemblySquare"``).

    Keyword Args:
        robots (str): the robot. Defaults to ``"Panda"``.
        control_freq (int): control frequency (Hz). Defaults to 20.
        camera_size (int): height and width of the images. Defaults to 84.
        max_episode_steps (int, optional): the horizon (a truncation); defaults to robomimic's
            (400 for the three tasks).
        hard_reset (bool): reload the MuJoCo model at every reset (robosuite's default; only
            needed for visual domain randomisation). Defaults to ``False``.
        env_kwargs (dict, optional): more keyword arguments of ``robosuite.make``.
        **kwargs: the keyword arguments of :class:`RobosuiteWrapper` (``low_dim_keys``,
            ``image_keys``, ``from_pixels``, ``terminate_on_success``, ``device``, ...).

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift")
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape, td["action"].shape, env.action_spec.space.high.tolist()
        (torch.Size([3, 19]), torch.Size([3, 7]), [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
        >>> env.close()
    """

    def __init__(
        self,
        env_name: str,
        *,
        robots: str = "Panda",
        control_freq: int = 20,
        camera_size: int = 84,
        max_episode_steps: int | None = None,
        hard_reset: bool = False,
        env_kwargs: dict | None = None,
        **kwargs,
    ):
        if max_episode_steps is None:
            max_episode_steps = _TASKS[env_name].horizon if env_name in _TASKS else 400
        clash = sorted(set(env_kwargs or {}) & set(_OWN_KEYWORDS))
        if clash:
            # the cameras are named by the image keys (robomimic's "<camera>_image")
            own = "image_keys" if clash[0] == "cameras" else clash[0]
            raise ValueError(
                f"env_kwargs holds {clash}, which are RobosuiteEnv's own keyword arguments: pass "
                f"them as RobosuiteEnv(..., {own}=...)."
            )
        kwargs.update(env_name=env_name, robots=robots, control_freq=control_freq,
                      camera_size=camera_size, hard_reset=hard_reset, env_kwargs=dict(env_kwargs or {}))
        super().__init__(max_episode_steps=max_episode_steps, **kwargs)

    def _check_kwargs(self, kwargs: dict):
        if "env_name" not in kwargs:
            raise TypeError("RobosuiteEnv needs an env_name.")

    def _build_env(self, env_name, robots, control_freq, camera_size, hard_reset, env_kwargs,
                   **unknown):
        if unknown:
            raise TypeError(
                f"RobosuiteEnv got unexpected keyword argument(s) {sorted(unknown)}; keywords of "
                f"robosuite.make go in env_kwargs={{...}}."
            )
        return _make_robosuite(env_name, robots=robots, control_freq=control_freq,
                               cameras=_cameras(self.image_keys), camera_size=camera_size,
                               hard_reset=hard_reset, **env_kwargs)

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}(env_name={self._constructor_kwargs['env_name']!r}, "
                f"batch_size={self.batch_size}, device={self.device})")


# the keywords RobosuiteEnv forwards to _make_robosuite itself (env_kwargs must not repeat them)
_OWN_KEYWORDS = ("robots", "control_freq", "camera_size", "hard_reset", "cameras")


class RobosuiteGymEnv(gym.Env):
    """A robosuite task behind the gymnasium API, for code that steps gymnasium envs (the
    batched rollout builder, :mod:`torchrl_vfo.data.rollout`).

    The observation is the flat float32 ``"observation"`` vector of :class:`RobosuiteEnv`
    (``low_dim_keys`` concatenated), the reward robosuite's, ``terminated`` the success (with
    ``terminate_on_success``) and ``truncated`` the horizon, as in :class:`RobosuiteEnv`;
    ``info`` holds ``"success"`` and ``"obs"`` (robosuite's raw observation dict, which the
    scripted demonstrators read) and, with ``image_keys``, ``"images"``: ``{key: uint8 [H, W,
    3]}`` flipped upright as :class:`RobosuiteEnv` gives them (what the image rollout builder,
    :mod:`torchrl_vfo.data.image_rollout`, records). ``reset(seed=s)`` reseeds the private RNG
    that draws the initial placement, so episode ``s`` is the same whichever env runs it.

    Args:
        env_name (str): a robosuite environment name (see :data:`ROBOSUITE_TASKS`).

    Keyword Args:
        max_episode_steps (int, optional): the horizon; defaults to robomimic's.
        terminate_on_success (bool): end the episode at the first success. Defaults to ``True``.
        low_dim_keys (sequence of str): the concatenated entries. Defaults to :data:`LOW_DIM_KEYS`.
        image_keys (sequence of str): camera images returned in ``info["images"]`` (robomimic
            names, ``"<camera>_image"``, e.g. :data:`IMAGE_KEYS`). Defaults to none.
        **env_kwargs: over robomimic's settings: ``robots``, ``control_freq``, ``cameras``
            (rendered into ``info["obs"]`` only), ``camera_size``, ``hard_reset`` and any keyword
            of ``robosuite.make``.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.envs.robosuite import RobosuiteGymEnv
        >>> env = RobosuiteGymEnv("Lift")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype, env.action_space.shape, info["success"]
        ((19,), dtype('float32'), (7,), False)
        >>> env.close()
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env_name: str,
        *,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = True,
        low_dim_keys: Sequence[str] = LOW_DIM_KEYS,
        image_keys: Sequence[str] = (),
        **env_kwargs,
    ):
        if max_episode_steps is None:
            max_episode_steps = _TASKS[env_name].horizon if env_name in _TASKS else 400
        self.max_episode_steps, self.low_dim_keys = _checked_settings(max_episode_steps, low_dim_keys)
        self.image_keys = tuple(image_keys)
        self._flip = _flip_images(None)  # resolved once: robosuite's convention does not change per step
        if self.image_keys:
            if "cameras" in env_kwargs:
                raise ValueError("Pass the cameras either as image_keys or as cameras, not both.")
            env_kwargs["cameras"] = _cameras(self.image_keys)
        self.env = _make_robosuite(env_name, **env_kwargs)
        self.env_name = env_name
        self.terminate_on_success = bool(terminate_on_success)
        self._np_rng = np.random.RandomState()
        self._elapsed = 0
        try:
            dim = self._flat(self._raw_reset()).shape[0]
        except BaseException:
            self.env.close()
            raise
        low, high = self.env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

    def _raw_reset(self) -> dict:
        with _private_numpy_rng(self._np_rng):
            self.env.reset()
            return self.env._get_observations(force_update=True)

    def _flat(self, obs: dict) -> np.ndarray:
        return np.concatenate(list(_low_dim(obs, self.low_dim_keys).values()))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._np_rng = _seeded_rng(seed)
        obs = self._raw_reset()
        self._elapsed = 0
        return self._flat(obs), self._info(obs, bool(self.env._check_success()))

    def step(self, action):
        with _private_numpy_rng(self._np_rng):
            obs, reward, env_done, _ = self.env.step(np.asarray(action, dtype=np.float64))
        self._elapsed += 1
        success = bool(self.env._check_success())
        terminated = success and self.terminate_on_success
        truncated = (self._elapsed >= self.max_episode_steps or bool(env_done)) and not terminated
        return self._flat(obs), float(reward), terminated, truncated, self._info(obs, success)

    def _info(self, obs: dict, success: bool) -> dict:
        info = {"success": success, "obs": obs}
        if self.image_keys:
            info["images"] = {key: _image(obs, key, self._flip) for key in self.image_keys}
        return info

    def close(self):
        self.env.close()
