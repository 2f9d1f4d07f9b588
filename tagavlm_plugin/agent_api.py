"""The agent contract every harness drives: ``reset`` an episode, then ``act`` on observations.

An agent with ``typed_observations = True`` (TagaVLM and the baselines) receives
:class:`Observation` objects: the viewpoint it stands on, its position, heading, elevation and view,
and the :class:`CandidateView` of every navigable neighbour (the view in which it is seen, its
angles and distance). The adapters build them from their harness's own objects
(``harness_adapters.observations``), so the plugin holds no harness's key names. Privileged fields
(``ground_truth_path``, ``goal_distance``) are filled only for agents with
``requires_privileged = True``. An agent without the flag receives the harness's native
observation instead (privileged keys removed), for agents written against a harness's dicts.

Calling an agent directly with a harness's native observation works once an adapter has registered
a converter (:func:`register_observation_converter`; importing ``harness_adapters`` registers the
one for DUET-shaped dicts): :func:`as_observation` turns it into an :class:`Observation`.

An :class:`Action` is either stop or a move along ``path``: the viewpoints the harness walks
through, each hop a graph edge from the previous position, ending at the chosen node. A global
action (backtracking to a node seen earlier) is a multi-hop path; a local one has one hop.

Harnesses call ``act_batch`` at most ``max_decisions`` times per episode and end the episode
after the last one, whether or not it was a stop; batches may mix episodes at different steps,
and an element that has stopped is no longer passed in.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Sequence

PRIVILEGED_KEYS = ("gt_path", "distance", "path_id", "gt_end_vps", "gt_obj_id")
"""Keys of a harness's native observation that an evaluation-mode agent must never read (``path_id``
leaks episode identity; ``gt_end_vps`` / ``gt_obj_id`` are REVERIE's goal viewpoints and target
object); the harness loop removes them. :class:`Observation` holds none of them."""


@dataclass(frozen=True)
class Episode:
    """What an agent may know at the start of an episode."""

    instr_id: str
    scan: str
    start_viewpoint: str
    heading: float
    instruction: str


@dataclass(frozen=True)
class CandidateView:
    """A navigable neighbour as seen from the current viewpoint."""

    viewpoint: str
    position: Sequence[float]
    """(x, y, z) in metres, as the harness gives it."""
    view_index: int
    """The discrete view (0..35) in which the neighbour is seen."""
    heading: float | None = None
    """Heading of the neighbour relative to the agent's current heading, radians."""
    elevation: float | None = None
    """Elevation of the neighbour relative to the agent's current elevation, radians."""
    distance: float | None = None
    """Metres from the current viewpoint, when the harness says."""


@dataclass(frozen=True)
class ObjectView:
    """An object visible from the current viewpoint (REVERIE's remote grounding).

    ``sightings`` are ``(view_index, (x, y, w, h))`` pairs: every discrete view that shows the object
    and its box there, in pixels of a 640 x 480 view (REVERIE's ``BBoxes.json`` convention; a store
    holding another view size scales them).
    """

    obj_id: str
    sightings: tuple[tuple[int, tuple[float, float, float, float]], ...]

    def largest(self) -> tuple[int, tuple[float, float, float, float]]:
        """The sighting with the largest box (the first such on ties): the view the object is shown by."""
        if not self.sightings:
            raise ValueError(f"object {self.obj_id} has no sighting")
        return max(self.sightings, key=lambda s: s[1][2] * s[1][3])


@dataclass(frozen=True)
class Observation:
    """What an agent sees at one decision. Fields a harness does not provide are ``None``."""

    viewpoint: str
    position: Sequence[float] | None = None
    """(x, y, z) of ``viewpoint`` in metres."""
    candidates: tuple[CandidateView, ...] | None = None
    """Every navigable neighbour, in the harness's order."""
    instr_id: str | None = None
    scan: str | None = None
    heading: float | None = None
    """Absolute camera heading, radians."""
    elevation: float | None = None
    """Absolute camera elevation, radians."""
    view_index: int | None = None
    """The discrete view the camera looks along."""
    instruction: str | None = None
    ground_truth_path: tuple[str, ...] | None = None
    """Privileged: the episode's ground-truth path (only for ``requires_privileged`` agents)."""
    goal_distance: float | None = None
    """Privileged: geodesic metres to the goal (REVERIE: to the nearest goal viewpoint)."""
    objects: tuple[ObjectView, ...] | None = None
    """Objects visible from ``viewpoint`` (grounding tasks such as REVERIE; ``None`` elsewhere)."""
    goal_viewpoints: tuple[str, ...] | None = None
    """Privileged (REVERIE): the viewpoints from which the target object is visible."""
    target_object: str | None = None
    """Privileged (REVERIE): the target object's id."""

    def candidate_viewpoints(self) -> list[str]:
        """The neighbours' viewpoint ids in order (empty when the harness gives none)."""
        return [c.viewpoint for c in self.candidates or ()]


ObservationConverter = Callable[[Any, bool], "Observation | None"]
"""``converter(native_observation, privileged) -> Observation``, or ``None`` for a shape it does not know."""
_CONVERTERS: list[ObservationConverter] = []


def register_observation_converter(converter: ObservationConverter) -> None:
    """Let :func:`as_observation` read one harness's native observations (adapters call this)."""
    if converter not in _CONVERTERS:
        _CONVERTERS.append(converter)


def as_observation(observation: Any, privileged: bool = False) -> Observation:
    """``observation`` as an :class:`Observation`; a native one through the registered converters.

    With ``privileged=False`` the privileged fields are never read from a native observation.
    """
    if isinstance(observation, Observation):
        return observation
    for converter in _CONVERTERS:
        converted = converter(observation, privileged)
        if converted is not None:
            return converted
    raise TypeError(f"cannot read an observation of type {type(observation).__name__}: pass an "
                    f"agent_api.Observation, or import the adapter that registers a converter for it "
                    f"(harness_adapters does for DUET-shaped dicts)")


@dataclass
class Action:
    """One decision. ``path`` is empty for stop; otherwise hops ending at the target node."""

    stop: bool
    path: list[str] = field(default_factory=list)
    scores: dict[str, float] | None = None
    """Optional probability per valid action, keyed by ``"stop"`` or a viewpoint id."""

    def __post_init__(self) -> None:
        if self.stop and self.path:
            raise ValueError("a stop action has no path")
        if not self.stop and not self.path:
            raise ValueError("a move action needs a non-empty path")

    @property
    def target(self) -> str | None:
        return None if self.stop else self.path[-1]

    @classmethod
    def stop_here(cls, scores: dict[str, float] | None = None) -> "Action":
        return cls(stop=True, path=[], scores=scores)

    @classmethod
    def move(cls, path: Sequence[str], scores: dict[str, float] | None = None) -> "Action":
        return cls(stop=False, path=list(path), scores=scores)


class NavAgent(abc.ABC):
    """Base class of every agent (baselines and TagaVLM).

    Subclasses implement :meth:`reset_batch` and :meth:`act_batch`. ``observations[i]`` in
    ``act_batch`` belongs to ``episodes[i]`` of the last ``reset_batch`` unless the harness passes
    ``indices`` (positions into that episode list) for a partial batch.
    """

    name: ClassVar[str] = "agent"
    requires_privileged: ClassVar[bool] = False
    typed_observations: ClassVar[bool] = False
    """True: ``act_batch`` receives :class:`Observation` objects; False: the harness's native ones."""
    grounds_objects: ClassVar[bool] = False
    """True: the agent names an object when an episode of a grounding task ends (:meth:`ground_batch`)."""

    @abc.abstractmethod
    def reset_batch(self, episodes: Sequence[Episode]) -> None:
        """Start new episodes; forget everything about earlier ones."""

    @abc.abstractmethod
    def act_batch(self, observations: Sequence[Any], indices: Sequence[int] | None = None) -> list[Action]:
        """One decision for each observation (``indices`` maps them onto the reset episodes)."""

    def ground_batch(self, observations: Sequence[Observation], indices: Sequence[int] | None = None
                     ) -> list[str | None]:
        """At the end of episodes of a grounding task (REVERIE): the predicted object id for each final
        observation (its ``objects`` are the candidates), ``None`` for no prediction. The harness loop
        calls it once per episode that ended, stop or budget, when the harness provides objects and
        :attr:`grounds_objects` is True; the default predicts nothing."""
        return [None for _ in observations]

    def reset(self, episode: Episode) -> None:
        self.reset_batch([episode])

    def act(self, observation: Any) -> Action:
        return self.act_batch([observation])[0]
