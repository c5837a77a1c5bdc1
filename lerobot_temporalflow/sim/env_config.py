"""The shape of a simulator adapter: the base of the plugin's ``--env.type=`` configs (temporalflow_toy,
so101_pickplace, so101_sweep) and their gymnasium registration.

LeRobot 0.7.1 builds an env type's vector envs from ``EnvConfig.sim_settings()`` (``make_env`` -> the "gym"
integration -> ``gym.make(gym_id, **gym_kwargs)``), hands the policy ``features`` renamed by ``features_map``
(``envs.utils.env_to_policy_features``) and takes the env-side processors from ``get_env_processors()`` (identity for
these envs, LeRobot's default). Everything an adapter repeats of that lives here once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
from gymnasium.envs.registration import registry as gym_registry
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

# The class attributes an adapter sets, and the field defaults it must state itself (EnvConfig's task=None and
# fps=30 would build no env / run at a rate the recordings were not made at).
ADAPTER_ATTRIBUTES = ("GYM_ID", "CAMERAS", "STATE_DIM", "ACTION_DIM")
ADAPTER_DEFAULTS = ("task", "fps", "episode_length")


def register_gym_env(gym_id: str, entry_point, **kwargs) -> None:
    """``gym.register`` unless ``gym_id`` already is (gymnasium warns on a second registration): the adapter's module
    runs it at import."""
    if gym_id not in gym_registry:
        gym.register(id=gym_id, entry_point=entry_point, **kwargs)


@dataclass
class SimEnvConfig(EnvConfig):
    """Base of the plugin's simulator env types. An adapter is one module that

    1. defines a gymnasium env whose observation is ``{"pixels": {camera: (H, W, 3) uint8, ...}, "agent_pos": (S,)
       float32}``, whose ``info`` carries ``is_success`` (what lerobot-eval scores) and which sets ``task`` /
       ``task_description`` (the prompt lerobot-eval adds), and registers it on import with ``register_gym_env``;
    2. subclasses this config, decorated ``@EnvConfig.register_subclass("<env type>")`` and ``@dataclass``, with
       - the class attributes ``GYM_ID`` (the id it registered), ``CAMERAS`` (camera name -> default (H, W)),
         ``STATE_DIM`` and ``ACTION_DIM``;
       - its own defaults of ``task`` (GYM_ID after the namespace), ``fps`` (the env's control rate, which
         eval_hooks checks against the policy's history rate) and ``episode_length``;
       - its own options as fields, handed to the env by ``env_kwargs()`` and checked by ``validate()`` (raise
         ValueError naming the field); ``camera_shapes()`` where an option sizes the cameras or gives only some of CAMERAS.
    The base provides ``features`` / ``features_map`` (``action``, ``agent_pos`` -> ``observation.state``,
    ``pixels/<camera>`` -> ``observation.images.<camera>``, so recordings need no rename map), ``gym_id``,
    ``package_name`` and ``gym_kwargs`` (``env_kwargs()`` plus ``max_episode_steps=episode_length``). It owns
    ``__post_init__``; an adapter that lacks one of the above fails with one TypeError naming what is missing.
    """

    GYM_ID: ClassVar[str]
    CAMERAS: ClassVar[dict[str, tuple[int, int]]]
    STATE_DIM: ClassVar[int]
    ACTION_DIM: ClassVar[int]

    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)
    # steps before lerobot-eval truncates an episode (gym's max_episode_steps); each adapter states its own
    episode_length: int = 0

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "__post_init__" in cls.__dict__:
            raise TypeError(f"{cls.__name__}: SimEnvConfig owns __post_init__ (it builds the features); "
                            "check the adapter's options in validate() instead")

    def __post_init__(self):
        check_adapter(type(self))
        self.validate()
        unknown = sorted(set(self.camera_shapes()) - set(self.CAMERAS))
        if unknown:
            raise TypeError(f"{type(self).__name__}.camera_shapes() names {unknown}, which CAMERAS does not")
        # In place, as LeRobot's configs that derive their features do (IsaaclabArenaEnvConfig). The two fields are
        # redeclared above with no comment, as each adapter declared them before this base: draccus's --help takes
        # a field's comment for its help, and EnvConfig's (lerobot-eval fills them from a descriptor) is not so here.
        self.features.update(self._declared_features())
        self.features_map.update({ACTION: ACTION, "agent_pos": OBS_STATE,
                                  **{f"pixels/{name}": f"{OBS_IMAGES}.{name}" for name in self.camera_shapes()}})

    def _declared_features(self) -> dict[str, PolicyFeature]:
        shapes = self.camera_shapes()  # the cameras these options give, each at its size
        return {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.STATE_DIM,)),
            **{f"pixels/{name}": PolicyFeature(type=FeatureType.VISUAL, shape=(*shapes[name], 3))
               for name in shapes},
        }

    # ---------------------------------------------------------------------------------------- what adapters override
    def validate(self) -> None:
        """Check the adapter's own options (ValueError naming the field); nothing by default."""

    def camera_shapes(self) -> dict[str, tuple[int, int]]:
        """(H, W) of each camera's ``pixels/<camera>`` these options give (a subset of CAMERAS); CAMERAS by default."""
        return dict(self.CAMERAS)

    def env_kwargs(self) -> dict:
        """The env constructor's keyword arguments for these options (max_episode_steps is added by gym_kwargs)."""
        return {}

    # ---------------------------------------------------------------------------------------- LeRobot's EnvConfig
    @property
    def package_name(self) -> str:
        return type(self).__module__  # the module whose import registers GYM_ID (EnvConfig's: gym_<type>)

    @property
    def gym_id(self) -> str:
        return self.GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {**self.env_kwargs(), "max_episode_steps": self.episode_length}


def check_adapter(cls: type) -> None:
    """One TypeError listing what the adapter class ``cls`` lacks of SimEnvConfig's contract (its docstring)."""
    own = cls.__mro__[: cls.__mro__.index(SimEnvConfig)]  # the adapter and its bases below SimEnvConfig
    missing = [f"class attribute {a}" for a in ADAPTER_ATTRIBUTES if not hasattr(cls, a)]
    missing += [f"a default of its own for `{f}`" for f in ADAPTER_DEFAULTS if not any(f in c.__dict__ for c in own)]
    if hasattr(cls, "GYM_ID") and cls.GYM_ID not in gym_registry:
        missing.append(f"the gymnasium registration of {cls.GYM_ID!r} (register_gym_env in {cls.__module__})")
    if missing:
        raise TypeError(f"{cls.__name__} is not a complete SimEnvConfig adapter: it lacks {'; '.join(missing)} "
                        "(see lerobot_temporalflow.sim.env_config.SimEnvConfig)")
