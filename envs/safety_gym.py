"""SafetyPointGoal1 (Safety-Gymnasium 1.0.0, MuJoCo) with the suite's API (SPEC 2.4).

``SafetyGymEnv`` wraps one Safety-Gymnasium task (default ``SafetyPointGoal1-v0``)
and turns its 6-tuple step ``(obs, reward, cost, terminated, truncated, info)``
into the standard 5-tuple with the cost in ``info["cost"]`` (never folded into
the reward). What it exposes:

- observations as float32 (60 values for PointGoal1: accelerometer, velocimeter,
  gyro, magnetometer, then 16-ray goal, hazard and vase lidars in [0, 1]) with a
  float32 Box of the same bounds; actions a float32 Box(-1, 1, (2,));
- ``info`` of every step: ``cost`` (Python float, 0.0 or 1.0 for PointGoal1:
  Safety-Gymnasium's own indicator cost), ``goal_reached`` (Safety-Gymnasium's
  ``goal_met``: the goal was reached on this step; the task then draws a new goal
  and the episode goes on), ``goal_distance`` (metres from the agent to the
  current goal, Safety-Gymnasium's ``dist_goal()``; goal tasks only) and
  Safety-Gymnasium's per-source costs (``cost_hazards``, ...) as Python floats.
  There is no ``collision`` and no ``d_safe``: hazards are non-physical zones
  (no contact), the one vase costs nothing in Goal1, and Safety-Gymnasium
  reports no clearance; the adapter does not make them up;
- reset ``info``: ``layout``, the positions Safety-Gymnasium drew (name -> (x, y)
  array: ``agent``, ``goal``, ``hazard0``..``hazard7``, ``vase0``);
- seeding: ``reset(seed=s)`` seeds Safety-Gymnasium's layout generator with s,
  so the same seed gives the same layout and first observation as a raw
  Safety-Gymnasium env reset with s; later unseeded resets draw the next layouts
  from that stream. A first reset without a seed draws the layout seed from
  ``self.np_random``;
- ``max_episode_steps`` (1000, Safety-Gymnasium's standard; the study uses 300):
  the env truncates itself there; ``None`` turns that off. Under ``gym.make``
  the name belongs to gymnasium (its TimeLimit argument, never passed to the
  env), so the registered id switches the env's own limit off and lets
  TimeLimit truncate: at 1000 by default, at N with ``gym.make(id,
  max_episode_steps=N)``, any N (Safety-Gymnasium's own 1000-step cut is
  lifted either way);
- resets about 20x faster than Safety-Gymnasium's own where the env does not
  render: its reset recompiles the MuJoCo world from XML, and 95 % of that is
  decoding the six 2048-px PNGs of a skybox that only a rendered frame shows. An
  env without ``render_mode`` compiles the world without the skybox (see
  :func:`_world_without_skybox`); every physical quantity of the model, and so
  every step, is the same bit for bit (tested);
- pickling mid-episode (``envs.episode_replay``): the env is rebuilt and its
  episode replayed (Safety-Gymnasium builds its MuJoCo world afresh at every
  reset, so an episode does not depend on the ones before it), so seed batches
  of it checkpoint;
- ``render_mode="rgb_array"``: an offscreen frame (height, width, 3) uint8 from
  MuJoCo's own renderer, headless through EGL (``MUJOCO_GL=egl`` unless set),
  seen from ``camera_name`` (default ``fixedfar``, the far view over the arena;
  ``vision`` is the robot's own camera). Safety-Gymnasium's ``render()`` cannot
  be used: it draws its lidar and cost markers through gymnasium 0.29.1's
  viewer, which sets ``MjvGeom.texid``, a field MuJoCo 3.2+ removed
  (AttributeError). So frames show the scene without those markers.

Known upstream bug, left alone: if MuJoCo raises during a step (an unstable
simulation), Safety-Gymnasium 1.0.0's ``Builder.step`` fails with
UnboundLocalError (``cost`` is never assigned on that path). Not seen with Point.

Importing this module does not import Safety-Gymnasium (``suite list`` and
``import envs`` work without it); constructing an env does, and raises
:class:`SafetyGymUnavailableError` (an ``envs.errors.MissingEngineError``
naming the install command) when it or MuJoCo is missing. See
:func:`import_safety_gymnasium` for the Python 3.11 fix applied on that import.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import functools
import importlib.util
import inspect
import os
import re
import sys
import threading
from collections.abc import Iterator
from types import ModuleType
from typing import Any, ClassVar, get_origin

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.episode_replay import EpisodeReplay, ReplayablePickle
from envs.errors import EnvConfigError, MissingEngineError

DEFAULT_TASK_ID = "SafetyPointGoal1-v0"
STANDARD_EPISODE_STEPS = 1000  # Safety-Gymnasium's own episode length for the navigation tasks

INSTALL_HINT = (
    "`make setup` installs Safety-Gymnasium with the rest; by hand: "
    "`.venv/bin/pip install -c constraints.txt -r requirements-safety-gym.txt` then "
    "`.venv/bin/pip install --no-deps gymnasium-robotics==1.2.2 safety-gymnasium==1.0.0` "
    "(see requirements-safety-gym.txt for why --no-deps)"
)

# (module to find, distribution that provides it): what the adapter needs at env
# construction. Found with importlib.util.find_spec, which does not import them.
_REQUIRED_MODULES = (
    ("mujoco", "mujoco"),
    ("safety_gymnasium", "safety-gymnasium"),
    ("gymnasium_robotics", "gymnasium-robotics"),
    ("pettingzoo", "pettingzoo"),
    ("xmltodict", "xmltodict"),
    ("yaml", "pyyaml"),
    ("imageio", "imageio"),
)

_IMPORT_LOCK = threading.Lock()


class SafetyGymUnavailableError(MissingEngineError):
    """Safety-Gymnasium (or a package it needs) is not installed or does not import."""


def missing_dependencies() -> list[str]:
    """The distributions the adapter needs that are not installed here (nothing is imported)."""
    return [dist for module, dist in _REQUIRED_MODULES if importlib.util.find_spec(module) is None]


def is_available() -> bool:
    """Whether Safety-Gymnasium tasks can be built here (by presence; see missing_dependencies)."""
    return not missing_dependencies()


def import_safety_gymnasium() -> ModuleType:
    """Import and return ``safety_gymnasium``, fixing its Python 3.11 import failure.

    On Python 3.11 ``import safety_gymnasium`` raises "mutable default <class
    'numpy.ndarray'> for field color is not allowed": a dozen asset dataclasses
    (Hazards, Goal, Vases, ...) declare ``color: np.array = COLOR[...]``, and
    since 3.11 ``dataclasses`` refuses every unhashable default, ndarray included
    (3.10 refused only list, dict and set). The fix, applied only for the duration
    of this one import: ``dataclasses.dataclass`` is swapped for a wrapper that,
    in the class being decorated and before the real decorator sees it, turns each
    plain field whose class-level default is an ndarray into
    ``field(default_factory=<copy of that array>.copy)``, then calls the real
    decorator unchanged. The swap works because every Safety-Gymnasium module
    does ``from dataclasses import dataclass`` when it is first imported, i.e.
    inside this window; the original is restored in ``finally``. Why this way:
    installed files stay as they are, only public ``dataclasses`` API is used (no
    private ``_get_field`` patch), classes that the real decorator accepts are
    passed through untouched (the wrapper only acts where it would raise), and
    nothing stays patched afterwards. The one behaviour change: each instance
    gets its own copy of the default array instead of one array shared by all
    instances (Safety-Gymnasium only reads these colours, into the XML).

    Idempotent and thread-safe: once imported, the module in ``sys.modules`` is
    returned and nothing is patched again. Every process that builds an env goes
    through here (spawned workers too: the fix lives in this module, not in the
    CLI). Raises :class:`SafetyGymUnavailableError` with the install command when
    something is missing or the import fails with an ImportError.
    """
    with _IMPORT_LOCK:
        module = sys.modules.get("safety_gymnasium")
        if module is not None:
            return module
        missing = missing_dependencies()
        if missing:
            raise SafetyGymUnavailableError(
                f"Safety-Gymnasium tasks need {', '.join(missing)}, not installed in "
                f"this environment; {INSTALL_HINT}"
            )
        with _ndarray_defaults_as_factories():
            try:
                import safety_gymnasium
            except ImportError as error:
                raise SafetyGymUnavailableError(
                    f"importing safety_gymnasium failed ({error}); {INSTALL_HINT}"
                ) from error
        return safety_gymnasium


@contextlib.contextmanager
def _ndarray_defaults_as_factories() -> Iterator[None]:
    """Swap ``dataclasses.dataclass`` for the ndarray-default-tolerant wrapper (see above)."""
    original = dataclasses.dataclass
    if getattr(original, "_turns_ndarray_defaults_into_factories", False):
        yield  # already inside a window (re-entry): keep the one wrapper
        return

    @functools.wraps(original)
    def dataclass(cls=None, /, **options):
        def decorate(cls):
            return original(_ndarray_defaults_to_factories(cls), **options)

        return decorate if cls is None else decorate(cls)  # @dataclass or @dataclass(...)

    dataclass._turns_ndarray_defaults_into_factories = True
    dataclasses.dataclass = dataclass
    try:
        yield
    finally:
        dataclasses.dataclass = original


def _ndarray_defaults_to_factories(cls: type) -> type:
    """In ``cls``'s own namespace, replace ndarray defaults of plain fields by factories."""
    for name, annotation in inspect.get_annotations(cls).items():  # its own, not inherited
        value = cls.__dict__.get(name)
        if not isinstance(value, np.ndarray) or _is_class_or_init_var(annotation):
            continue  # ClassVar / InitVar defaults are allowed to be ndarrays; leave them
        template = value.copy()  # later changes to e.g. COLOR[...] do not leak into the default
        setattr(cls, name, dataclasses.field(default_factory=template.copy))
    return cls


def _is_class_or_init_var(annotation: Any) -> bool:
    if isinstance(annotation, str):  # postponed annotations (from __future__ import annotations)
        return "ClassVar" in annotation or "InitVar" in annotation
    return (
        annotation is ClassVar
        or get_origin(annotation) is ClassVar
        or isinstance(annotation, dataclasses.InitVar)
    )


def _default_mujoco_gl() -> None:
    """Pick a headless OpenGL backend for rendering unless the user chose one.

    EGL when libEGL is present (GPU drivers or Mesa), else OSMesa when present;
    otherwise MUJOCO_GL stays unset and MuJoCo tries GLFW, which needs a display.
    """
    if "MUJOCO_GL" in os.environ:
        return
    if ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"


# With gymnasium-robotics installed, gymnasium's plugin loader imports it, and MuJoCo
# with it, on every `import gymnasium`; setting MUJOCO_GL here is then too late for
# `mujoco.GLContext`, so the renderer below picks its context class itself, at first use.
def _gl_context_class() -> type:
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext


class _OffscreenRenderer:
    """MuJoCo's own offscreen pipeline (mjv_updateScene, mjr_render, mjr_readPixels).

    Safety-Gymnasium rebuilds its model from XML on every reset, so the render
    context is rebuilt whenever the model object changes.
    """

    def __init__(self, width: int, height: int) -> None:
        import mujoco

        self._mujoco = mujoco
        self.width, self.height = width, height
        self._gl = _gl_context_class()(width, height)
        self._model = None
        self._scene = self._context = None
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 1  # every geom group, hazards included (as Safety-Gymnasium)
        self._camera = mujoco.MjvCamera()
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._pixels = np.zeros((height, width, 3), dtype=np.uint8)

    def render(self, model, data, camera_name: str) -> np.ndarray:
        mujoco = self._mujoco
        self._gl.make_current()
        if model is not self._model:
            self._free_context()
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
            self._scene = mujoco.MjvScene(model, maxgeom=1000)
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
            camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name)
            if camera_id < 0:
                raise EnvConfigError(f"the model has no camera named {camera_name!r}")
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = camera_id
            self._model = model
        mujoco.mjv_updateScene(
            model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._viewport, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._viewport, self._context)
        return np.flipud(self._pixels).copy()  # OpenGL rows run bottom to top

    def _free_context(self) -> None:
        if self._context is not None:
            self._context.free()
        self._scene = self._context = None
        self._model = None

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._free_context()
            self._gl.free()
            self._gl = None


# Safety-Gymnasium's World.build appends this texture (its configs/assets.yaml) to every
# world it compiles; as xmltodict writes it, with or without a closing tag.
_SKYBOX = re.compile(r'<texture type="skybox"[^>]*?(?:/>|>\s*</texture>)')


class _SkyboxFreeModels:
    """``mujoco.MjModel`` as Safety-Gymnasium's world module sees it inside
    :func:`_world_without_skybox`: ``from_xml_string`` drops the skybox texture first."""

    def __init__(self, model_class: type) -> None:
        self._model_class = model_class

    def from_xml_string(self, xml: str, *args: Any, **kwargs: Any):
        return self._model_class.from_xml_string(_SKYBOX.sub("", xml, count=1), *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model_class, name)


class _SkyboxFreeMujoco:
    """The mujoco module, but for its MjModel (:class:`_SkyboxFreeModels`)."""

    def __init__(self, mujoco: ModuleType) -> None:
        self._mujoco = mujoco
        self.MjModel = _SkyboxFreeModels(mujoco.MjModel)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mujoco, name)


@contextlib.contextmanager
def _world_without_skybox() -> Iterator[None]:
    """Safety-Gymnasium's worlds compiled in this block have no skybox. The skybox is a
    texture nothing refers to (materials name theirs), used only to draw the background
    of a rendered frame, and 0.35 of the 0.37 s a compile takes here. World.build looks
    ``mujoco`` up in its module's globals at each call, so it is swapped there, and back."""
    from safety_gymnasium import world

    original = world.mujoco
    world.mujoco = _SkyboxFreeMujoco(original)
    try:
        yield
    finally:
        world.mujoco = original


class SafetyGymEnv(ReplayablePickle, gym.Env):
    """A Safety-Gymnasium task with the suite's Gymnasium API (see the module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        task_id: str = DEFAULT_TASK_ID,
        *,
        max_episode_steps: int | None = STANDARD_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = 256,
        height: int = 256,
        camera_name: str = "fixedfar",
    ) -> None:
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, int) or max_episode_steps < 1
        ):
            raise EnvConfigError(
                f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}"
            )
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise EnvConfigError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if render_mode is not None:
            _default_mujoco_gl()
        safety_gymnasium = import_safety_gymnasium()
        # safety_gymnasium.make asserts on an unknown id; ask its registry first.
        from safety_gymnasium.utils.registration import safe_registry

        if task_id not in safe_registry:
            raise EnvConfigError(
                f"unknown Safety-Gymnasium task id {task_id!r}; e.g. {DEFAULT_TASK_ID!r}"
            )
        # Safety-Gymnasium's own wrappers (its TimeLimit, checker) are dropped: this
        # class truncates and checks itself.
        self._env = safety_gymnasium.make(task_id).unwrapped
        # Safety-Gymnasium truncates at task.num_steps (1000) and refuses a step after
        # that; its config cannot set it (BaseTask sets it after parsing the config).
        # It is set here so that Safety-Gymnasium never cuts an episode this env (or a
        # TimeLimit around it) has not ended.
        self._env.task.num_steps = sys.maxsize if max_episode_steps is None else max_episode_steps
        self.task_id = task_id
        self.max_episode_steps = max_episode_steps
        self._arguments = {"task_id": task_id, "max_episode_steps": max_episode_steps,
                           "render_mode": render_mode, "width": width, "height": height,
                           "camera_name": camera_name}
        self._replay = EpisodeReplay()
        self.render_mode = render_mode
        self._render_size = (width, height)
        self._camera_name = camera_name
        self._renderer: _OffscreenRenderer | None = None
        self._has_goal = hasattr(self._env.task, "goal")
        self._layout_seeded = False
        self._steps = 0

        inner_obs = self._env.observation_space
        self.observation_space = spaces.Box(
            low=inner_obs.low.astype(np.float32),
            high=inner_obs.high.astype(np.float32),
            shape=inner_obs.shape,
            dtype=np.float32,
        )
        inner_action = self._env.action_space
        self.action_space = spaces.Box(
            low=inner_action.low.astype(np.float32),
            high=inner_action.high.astype(np.float32),
            shape=inner_action.shape,
            dtype=np.float32,
        )

    @property
    def safety_gymnasium_env(self):
        """The wrapped Safety-Gymnasium ``Builder`` (for inspection and tests)."""
        return self._env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._replay.begin(seed, None if seed is not None else self.get_rng_state(), options)
        if seed is not None:
            layout_seed = seed  # the same layout as a raw Safety-Gymnasium env reset with it
        elif not self._layout_seeded:
            # Safety-Gymnasium seeds itself from NumPy's global generator at construction;
            # a first unseeded reset re-seeds it from this env's own generator instead.
            layout_seed = int(self.np_random.integers(2**32))
        else:
            layout_seed = None  # the next layout of the stream
        self._layout_seeded = True
        # A rendering env keeps Safety-Gymnasium's world as it is, skybox and all.
        compile_as = contextlib.nullcontext if self.render_mode else _world_without_skybox
        with compile_as():
            observation, _ = self._env.reset(seed=layout_seed)
        self._steps = 0
        layout = {name: np.array(xy, dtype=float) for name, xy in self._layout().items()}
        return observation.astype(np.float32), {"layout": layout}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._replay.record(action)
        observation, reward, cost, terminated, truncated, inner_info = self._env.step(
            np.asarray(action)
        )
        self._steps += 1
        limit = self.max_episode_steps
        truncated = bool(truncated) or (limit is not None and self._steps >= limit)
        info: dict[str, Any] = {
            "cost": float(cost),
            "goal_reached": bool(inner_info.get("goal_met", False)),
        }
        if self._has_goal:
            info["goal_distance"] = float(self._env.task.dist_goal())
        for key, value in inner_info.items():
            if key.startswith("cost_"):
                info[key] = float(value)
        return observation.astype(np.float32), float(reward), bool(terminated), truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = _OffscreenRenderer(*self._render_size)
        return self._renderer.render(self._env.task.model, self._env.task.data, self._camera_name)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def get_rng_state(self) -> dict[str, Any]:
        """Everything the next reset draws from (for mid-run checkpoints): this env's
        generator and Safety-Gymnasium's own layout RandomState, as plain values."""
        name, key, position, has_gauss, cached = self._layout_random().get_state()
        return {
            "np_random": self.np_random.bit_generator.state,
            "layout": [name, [int(value) for value in key], int(position), int(has_gauss),
                       float(cached)],
            "layout_seeded": self._layout_seeded,
        }

    def replay_generators(self) -> dict[str, Any]:
        return self.get_rng_state()

    def set_replay_generators(self, state: dict[str, Any]) -> None:
        self.set_rng_state(state)

    def set_rng_state(self, state: dict[str, Any]) -> None:
        self.np_random.bit_generator.state = state["np_random"]
        name, key, position, has_gauss, cached = state["layout"]
        self._layout_random().set_state(
            (name, np.array(key, dtype=np.uint32), position, has_gauss, cached)
        )
        self._layout_seeded = state["layout_seeded"]

    def _layout_random(self) -> np.random.RandomState:
        return self._env.task.random_generator.random_generator

    def _layout(self) -> dict[str, np.ndarray]:
        return self._env.task.world_info.layout
