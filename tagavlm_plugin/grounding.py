"""The object-grounding prompt (REVERIE): which object seen from the stop viewpoint is the target.

When a REVERIE episode stops, the candidates are the objects visible from the stop viewpoint; each
is shown as one image, its box cropped from the view where the box is largest. The model answers
``<obj>k</obj>`` (k = 1..K in the prompt's order) followed by :data:`prompt.ANSWER_END`, scored
over exactly those answers like a navigation decision, so it never gives an invalid one.

User turn (one line)::

    <nav>{instruction}</nav>candidate objects:{<obj><idx>1</idx><image></obj><obj><idx>2</idx><image></obj>...}

in the same ChatML framing as the navigation prompt (:func:`prompt.chatml`), with its own system
prompt (:func:`default_grounding_system_prompt`, replaceable by ``GroundingConfig.system_prompt``).
The i-th ``<image>`` is ``objects[i]``. :func:`object_crops` turns the typed observation's
:class:`~tagavlm_plugin.agent_api.ObjectView` list into the crops (each by its largest sighting),
refusing a malformed one with a line naming the object. This module knows text and crops, not
tensors; ``TagaVLMAgent.ground_batch`` runs the model on them.
"""
from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass
from typing import Sequence

from PIL import Image

from .agent_api import ObjectView
from .constants import IMAGE_PLACEHOLDER, NUM_VIEWS
from .prompt import ANSWER_END, chatml, check_instruction, check_system_prompt

OBJECT_ANSWER_TEMPLATE = "<obj>{index}</obj>"
BOX_VIEW_SIZE = (640, 480)
"""Width and height of the views the boxes are given in (REVERIE's, MatterSim's 640 x 480)."""


@dataclass(frozen=True)
class GroundingConfig:
    """The grounding step's options (``agent_options.grounding`` of a TagaVLM eval config)."""

    enabled: bool = True
    """False: the agent names no object (``grounds_objects`` is False, every ``pred_obj_id`` None)."""
    system_prompt: str | None = None
    """Replace the built-in system prompt (another checkpoint's wording)."""

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"GroundingConfig.enabled: expected true/false, got {self.enabled!r}")
        check_system_prompt(self.system_prompt, "GroundingConfig.system_prompt")


@dataclass(frozen=True)
class ObjectCrop:
    """One candidate object: its id, and the view and box (``x, y, w, h`` in 640 x 480 pixels) it is shown by."""

    obj_id: str
    viewpoint: str
    view_index: int
    box: tuple[float, float, float, float]


@dataclass
class GroundingPrompt:
    """A built grounding prompt; see the module docstring."""

    text: str
    system: str
    user: str
    objects: list[ObjectCrop]
    """In placeholder order: the i-th ``<image>`` of ``text`` shows ``objects[i]`` (answer ``<obj>i+1</obj>``)."""

    @property
    def valid_actions(self) -> dict[str, str]:
        """Answer string (without :data:`ANSWER_END`) -> object id."""
        return {OBJECT_ANSWER_TEMPLATE.format(index=k): obj.obj_id for k, obj in enumerate(self.objects, start=1)}

    def answer_text(self, obj_id: str, with_end: bool = True) -> str:
        """The answer naming ``obj_id``; ValueError when it is not a candidate."""
        for k, obj in enumerate(self.objects, start=1):
            if obj.obj_id == str(obj_id):
                answer = OBJECT_ANSWER_TEMPLATE.format(index=k)
                return answer + ANSWER_END if with_end else answer
        raise ValueError(f"object {obj_id!r} is not a candidate of this prompt "
                         f"({', '.join(o.obj_id for o in self.objects)})")

    def target_of(self, index: int | None) -> str:
        """Object id of a parsed answer index (1-based); ValueError when it names no candidate."""
        if index is None or not 1 <= index <= len(self.objects):
            raise ValueError(f"answer index {index!r} names no candidate object (1..{len(self.objects)})")
        return self.objects[index - 1].obj_id


def default_grounding_system_prompt() -> str:
    """Our grounding system prompt: role, task, context, response format, constraints."""
    return "\n".join([
        "# Role",
        "You are a navigation agent that has arrived where an instruction led it.",
        "",
        "# Task",
        "The instruction between <nav> and </nav> names an object. Choose which of the candidate "
        "objects in view is that object.",
        "",
        "# Context",
        "Each candidate appears inside <obj></obj> as its index i in <idx>i</idx>, followed by an image of it.",
        "",
        "# Response format",
        f"{OBJECT_ANSWER_TEMPLATE.format(index='{index}')} with the index of the object.",
        "",
        "# Constraints",
        "Reply with the answer only: no explanation and no other text.",
    ])


def build_grounding_prompt(instruction: str, objects: Sequence[ObjectCrop],
                           config: GroundingConfig | None = None, normalise: bool = True) -> GroundingPrompt:
    """The grounding prompt for ``objects`` (at least one; a stop with none visible has no grounding step)."""
    config = config or GroundingConfig()
    instruction = check_instruction(instruction, normalise, where="build_grounding_prompt")
    objects = list(objects)
    if not objects:
        raise ValueError("build_grounding_prompt: no candidate objects (nothing is visible from the stop viewpoint)")
    ids = [obj.obj_id for obj in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"build_grounding_prompt: object ids repeat: {ids}")
    tags = "".join(f"<obj><idx>{k}</idx>{IMAGE_PLACEHOLDER}</obj>" for k in range(1, len(objects) + 1))
    user = f"<nav>{instruction}</nav>candidate objects:{{{tags}}}"
    system = config.system_prompt if config.system_prompt is not None else default_grounding_system_prompt()
    return GroundingPrompt(text=chatml(system, user), system=system, user=user, objects=objects)


_OBJECT_RE = re.compile(r"<\s*obj\s*>\s*(\d+)\s*(?:<\s*/\s*obj\s*>|$|" + re.escape(ANSWER_END) + ")",
                        re.IGNORECASE)


def parse_object_answer(text: object) -> int | None:
    """The 1-based object index of the first ``<obj>k</obj>`` in ``text``, or None. Never raises."""
    if not isinstance(text, str):
        return None
    match = _OBJECT_RE.search(text)
    return int(match.group(1)) if match else None


def crop_object(view: Image.Image, box: Sequence[float], box_view_size: tuple[int, int] = BOX_VIEW_SIZE) -> Image.Image:
    """The part of ``view`` inside ``box`` (given in ``box_view_size`` pixels, scaled to the view's size).

    Edges are rounded outward to whole pixels and kept inside the image, and the crop is at least one
    pixel each way, so a box of a 640 x 480 view crops the same region from a downsized store.
    """
    width, height = view.size
    sx, sy = width / box_view_size[0], height / box_view_size[1]
    x, y, w, h = (float(v) for v in box)
    left = min(max(math.floor(x * sx), 0), width - 1)
    top = min(max(math.floor(y * sy), 0), height - 1)
    right = max(min(math.ceil((x + w) * sx), width), left + 1)
    bottom = max(min(math.ceil((y + h) * sy), height), top + 1)
    return view.crop((left, top, right, bottom))


def object_crops(objects: Sequence[ObjectView], viewpoint: str, where: str = "") -> list[ObjectCrop]:
    """One :class:`ObjectCrop` per object, in order, each shown by its largest sighting
    (:meth:`ObjectView.largest`). A sighting with a view index outside ``0..NUM_VIEWS - 1`` or a box
    that is not four finite numbers with a non-negative width and height, or an object with no
    sighting, raises ``ValueError`` naming the object (and ``where``, e.g. the episode)."""
    prefix = f"{where}: " if where else ""
    crops = []
    for obj in objects:
        if not obj.sightings:
            raise ValueError(f"{prefix}object {obj.obj_id} has no sighting (no view shows it, so it cannot be shown)")
        for sighting in obj.sightings:
            try:
                view_index, box = sighting
                box = tuple(float(v) for v in box)
            except (TypeError, ValueError):
                raise ValueError(f"{prefix}object {obj.obj_id}: sighting {sighting!r} is not "
                                 f"(view_index, (x, y, w, h))") from None
            try:
                index = None if isinstance(view_index, bool) else operator.index(view_index)
            except TypeError:
                index = None
            if index is None or not 0 <= index < NUM_VIEWS:
                raise ValueError(f"{prefix}object {obj.obj_id}: view index {view_index!r} is outside "
                                 f"0..{NUM_VIEWS - 1}")
            if len(box) != 4 or not all(math.isfinite(v) for v in box) or box[2] < 0 or box[3] < 0:
                raise ValueError(f"{prefix}object {obj.obj_id}: box {list(box)} in view {view_index} is not "
                                 "x, y, w, h (finite, w and h >= 0)")
        view_index, box = obj.largest()
        crops.append(ObjectCrop(str(obj.obj_id), viewpoint, operator.index(view_index), tuple(float(v) for v in box)))
    return crops


def object_image(store, scan: str, obj: ObjectCrop) -> Image.Image:
    """The crop of ``obj`` from ``store``'s view (an :class:`~tagavlm_plugin.image_stores.ImageStore`)."""
    return crop_object(store.view(scan, obj.viewpoint, obj.view_index), obj.box)
