"""model layer: the in-memory rig (setup) and what its cameras saw (observations).

Pure numpy: nothing here imports gtsam. Conventions (docs/conventions.md):

- ``a_T_b`` is a 4x4 homogeneous matrix mapping frame-b coordinates to frame a.
  Tree edges store ``parent_T_child``.
- Angles are radians inside (files hold degrees; the readers convert).
- Lengths are in the dataset's own unit.
- Pixel (0, 0) is the centre of the top-left pixel (OpenCV).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from ..errors import InputError

WORLD = "world"

JOINT_TYPES = ("fixed", "rigid", "casual", "measured", "revolute", "prismatic")


@dataclass(frozen=True)
class Joint:
    """How a frame sits in its parent.

    Attributes
    ----------
    type : str
        One of ``fixed, rigid, casual, measured, revolute, prismatic``.
    pose : ndarray (4, 4) or None
        ``fixed`` only: the constant ``parent_T_child`` (identity when absent in the file).
    axis : ndarray (3,) or None
        ``revolute``/``prismatic``: unit axis in the parent frame.
    value : str or None
        ``revolute``/``prismatic``: ``"measured"`` or ``"unknown"``.
    offset : float
        Added to the (scaled) joint value: radians (revolute) or length unit (prismatic).
    scale : str
        ``"known"`` (gain 1) or ``"unknown"`` (one estimated gain for the joint).
    sigma : float or None
        Encoder noise of a measured value (radians or length unit). ``None``: exact.
    sigma_rotation, sigma_translation : float or None
        ``measured`` only: the 1-sigma of each component of the measured pose's rotation
        (radians) and translation (length unit). ``None``: exact.
    estimate : tuple of str
        Noise levels to estimate from the data (``"sigma"``, ``"sigma_rotation"``,
        ``"sigma_translation"``): their fields are ``None`` until an estimator
        (``analysis.vce``) sets them.
    """

    type: str
    pose: np.ndarray | None = None
    axis: np.ndarray | None = None
    value: str | None = None
    offset: float = 0.0
    scale: str = "known"
    sigma: float | None = None
    sigma_rotation: float | None = None
    sigma_translation: float | None = None
    estimate: tuple[str, ...] = ()

    @property
    def noisy_pose(self) -> bool:
        """A ``measured`` pose with noise: a pose variable per configuration with a prior."""
        return self.type == "measured" and (
            self.sigma_rotation is not None or self.sigma_translation is not None
            or bool(self.estimate))

    @property
    def is_pose_variable(self) -> bool:
        """True for joints whose pose is one unknown (rigid) or one per configuration (casual)."""
        return self.type in ("rigid", "casual")

    @property
    def is_scalar_joint(self) -> bool:
        return self.type in ("revolute", "prismatic")

    @property
    def per_configuration(self) -> bool:
        """True when parent_T_child varies between configurations."""
        return self.type in ("casual", "measured", "revolute", "prismatic")


@dataclass(frozen=True)
class Frame:
    name: str
    parent: str
    joint: Joint


#: Parameter names of each camera model, in the order of the parameter vector.
MODEL_PARAMS: dict[str, tuple[str, ...]] = {
    "Cal3DS2": ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2"),
    "radial6": ("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6"),
    "Cal3Fisheye": ("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4"),
    "Cal3Unified": ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2", "xi"),
}


@dataclass(frozen=True)
class Camera:
    name: str
    frame: str
    image_size: tuple[int, int]  # (width, height) [px]
    model: str = "Cal3DS2"
    fix: tuple[str, ...] = ("s",)
    intrinsics: str = ""  # group name; cameras in one group share intrinsics

    @property
    def group(self) -> str:
        return self.intrinsics or self.name

    @property
    def param_names(self) -> tuple[str, ...]:
        return MODEL_PARAMS[self.model]


@dataclass(frozen=True)
class Target:
    name: str
    frame: str


@dataclass(frozen=True)
class Setup:
    """A rig: the kinematic tree, its cameras and targets, and named variants."""

    name: str
    unit: str
    frames: tuple[Frame, ...]
    cameras: tuple[Camera, ...]
    targets: tuple[Target, ...]
    variants: dict[str, dict[str, Joint]] = field(default_factory=dict)
    source: str = "setup.yaml"

    # ------------------------------------------------------------------ lookups
    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise KeyError(name)

    @property
    def frame_names(self) -> list[str]:
        return [f.name for f in self.frames]

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    def target(self, name: str) -> Target:
        for t in self.targets:
            if t.name == name:
                return t
        raise KeyError(name)

    def groups(self) -> dict[str, list[Camera]]:
        """Intrinsics groups, in order of first appearance: group name -> cameras."""
        out: dict[str, list[Camera]] = {}
        for c in self.cameras:
            out.setdefault(c.group, []).append(c)
        return out

    def tree(self) -> nx.DiGraph:
        """The kinematic tree as a networkx DiGraph (edges parent -> child, attribute ``joint``)."""
        g = nx.DiGraph()
        g.add_node(WORLD)
        for f in self.frames:
            g.add_edge(f.parent, f.name, joint=f.joint)
        return g

    def path_from_world(self, frame: str) -> list[str]:
        """Frames from the world's child down to ``frame`` (world excluded, ``frame`` included)."""
        parents = {f.name: f.parent for f in self.frames}
        out = []
        cur = frame
        while cur != WORLD:
            out.append(cur)
            cur = parents[cur]
        return out[::-1]

    def children(self, frame: str) -> list[str]:
        return [f.name for f in self.frames if f.parent == frame]

    def with_variant(self, variant: str | None) -> Setup:
        """The setup with a variant's joint overrides applied (``None``: unchanged)."""
        if variant is None or variant == "base":
            return self
        if variant not in self.variants:
            known = ", ".join(sorted(self.variants)) or "none"
            raise InputError(f"{self.source}: variants: no variant {variant!r} (known: {known})")
        over = self.variants[variant]
        frames = tuple(
            dataclasses.replace(f, joint=over[f.name]) if f.name in over else f
            for f in self.frames
        )
        return dataclasses.replace(self, frames=frames, name=f"{self.name}+{variant}")


@dataclass(frozen=True)
class Observation:
    """One camera image of one target in one configuration."""

    camera: str
    target: str
    image_points: np.ndarray  # (N, 2) [px]
    target_points: np.ndarray  # (N, 3) in the target frame [length unit]
    image: str = ""
    initial_pose: np.ndarray | None = None  # camera_T_target hint (4, 4)


@dataclass(frozen=True)
class Configuration:
    id: str
    measured: dict[str, float | np.ndarray]  # frame -> radians / length / 4x4 pose
    observations: tuple[Observation, ...]


@dataclass(frozen=True)
class CameraInfo:
    image_size: tuple[int, int]
    initial: dict[str, float] | None = None


@dataclass(frozen=True)
class Observations:
    cameras: dict[str, CameraInfo]
    configurations: tuple[Configuration, ...]
    source: str = "observations.json"

    def iter_observations(self):
        """Yield ``(config_index, obs_index_in_config, configuration, observation)``."""
        for ci, cfg in enumerate(self.configurations):
            for oi, ob in enumerate(cfg.observations):
                yield ci, oi, cfg, ob

    @property
    def n_observations(self) -> int:
        return sum(len(c.observations) for c in self.configurations)

    @property
    def n_points(self) -> int:
        return sum(len(o.image_points) for c in self.configurations for o in c.observations)

    def without(self, config_index: int, obs_index: int) -> Observations:
        """A copy without one observation (configurations keep their indices)."""
        cfgs = list(self.configurations)
        c = cfgs[config_index]
        obs = c.observations[:obs_index] + c.observations[obs_index + 1 :]
        cfgs[config_index] = dataclasses.replace(c, observations=obs)
        return dataclasses.replace(self, configurations=tuple(cfgs))
