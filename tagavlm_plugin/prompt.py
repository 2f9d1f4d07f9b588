"""The Interleaved Navigation Prompt (INP): ChatML text, node order, node images, answers.

This module knows text and node order, not model tensors. :func:`build_prompt` turns an
instruction and a :class:`~tagavlm_plugin.topo_map.TopoMap` into a :class:`NavPrompt`:

* ``text``: the whole ChatML conversation up to and including the assistant header
  (``<|im_start|>assistant\\n``), with exactly one :data:`IMAGE_PLACEHOLDER` per node;
* ``nodes``: the nodes in placeholder order (the i-th ``<image>`` of ``text`` is ``nodes[i]``,
  which is also column i of ``node_distances``), each with its prompt index and image spec;
* ``valid_actions``: answer string -> target viewpoint (``None`` for stop).

User-turn layout (``interleaved``, the paper's INP; one line, wrapped here at the ``;`` separators)::

    <nav>{instruction}</nav>historical observation:{<node><idx>1</idx><image></node>...};
    current observation:{<node><idx>V</idx><image></node>};
    candidate observation:{<node><idx>V+1</idx><image></node>...}

The braces are literal characters that delimit each list (an empty history is ``{}``), matching
the structure the authors' checkpoint was trained on; the history lists the visited nodes other
than the current one. ``images_first`` moves every ``<image>`` in front of the text (in node order)
and leaves ``<node><idx>i</idx></node>`` references; ``text_map`` appends a MapGPT-style
``;map:{node 1 is connected with nodes 2, 3; ...}`` connectivity description.

Training and inference build their text with the same function (:func:`chatml`), so the prompt
a model is trained on is byte-identical to the one it sees at evaluation (the authors' training
path doubled the system header). The target of a training sample is :meth:`NavPrompt.answer_text`,
which ends with :data:`ANSWER_END` so the closing ChatML token is part of the loss and of the
scored continuation.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal, Mapping

import numpy as np

from .constants import IMAGE_PLACEHOLDER, STOP_NODE_ID
from .topo_map import NodeKind, TopoMap

IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
ENDOFTEXT = "<|endoftext|>"
CHATML_SPECIAL_TOKENS = (ENDOFTEXT, IM_START, IM_END)
"""Qwen2's ChatML specials, in id order (151643, 151644, 151645 in the real vocabulary)."""
ANSWER_END = IM_END
"""Appended to every answer: the assistant turn closes with it, so it is trained and scored."""
STOP_ANSWER = "<stop>"
NODE_ANSWER_TEMPLATE = "<node>{index}</node>"

AUTHORS_SYSTEM_PROMPT = "\n".join([
    '# Role',
    'You are an autonomous robot programmed for navigation tasks.',
    '',
    '# Core Task',
    'Navigate between nodes on a topological map based on given instructions and visual information.',
    '',
    '# Context',
    '- You operate on a topological map with historical, current, and candidate nodes',
    '- Each node contains corresponding visual information',
    '- Navigation instructions will be provided within <nav></nav> tags',
    '- Node information will be provided within <node></node> tags',
    '- Node indices will be provided within <idx></idx> tags',
    '',
    '# Rules',
    '1. Analyze the navigation instructions',
    '2. Compare visual information at different nodes',
    '3. Select target node from candidate nodes only',
    '4. Make navigation decisions based on instructions and visual data',
    '',
    '# Response Format',
    '- If target node identified: <node>{node index}</node>',
    '- If current node is destination: <stop>',
    '- No other text or explanation allowed in response',
    '',
    '# Critical Requirements',
    '1. ONLY use specified response formats',
    '2. ONLY select from candidate nodes',
    '3. NEVER add additional text or explanations',
    '4. NEVER use any other tags or formats',
])
"""The system turn of the authors' ``conv_qwen_nav`` conversation (``llava/conversation.py`` of their
release), byte for byte: the released weights were trained on it. Their template writes the
``<|im_start|>system`` header into the text itself; :func:`chatml` adds it, so the whole prompt is
the same bytes. It is data (what the checkpoint saw), not our wording; see ``docs/FIDELITY.md``."""

RESERVED_STRINGS = (IMAGE_PLACEHOLDER, IM_START, IM_END, ENDOFTEXT)
"""Strings that must never appear inside an instruction or a system prompt (they would add images or turns)."""

Layout = Literal["interleaved", "images_first"]
ActionSpace = Literal["global", "local"]
NodeOrder = Literal["visit", "first_observation"]
_LAYOUTS: tuple[str, ...] = ("interleaved", "images_first")
_ACTION_SPACES: tuple[str, ...] = ("global", "local")
_NODE_ORDERS: tuple[str, ...] = ("visit", "first_observation")


@dataclass(frozen=True)
class PromptConfig:
    """Which INP variant to build (the paper's ablations)."""

    layout: Layout = "interleaved"
    """``interleaved``: each node's ``<image>`` inside its node tag (INP). ``images_first``: all
    images before the text, nodes referenced by index only (the "without INP" ablation)."""
    action_space: ActionSpace = "global"
    """``global``: stop or any node except the current one (backtracking allowed).
    ``local``: stop or a node directly connected to the current one (the "without GA" ablation)."""
    text_map: bool = False
    """Append a textual connectivity description (MapGPT style), the text-map ablation."""
    system_prompt: str | None = None
    """Replace the built-in system prompt (e.g. to match another checkpoint's wording)."""
    node_order: NodeOrder = "visit"
    """``visit``: visited nodes in order of first visit, the current node last (ours: the current slot
    always holds the current node). ``first_observation``: visited nodes in order of first
    observation and the last of them in the current slot, as the authors' agent does: after a
    backtrack that slot holds another node, and the node the agent stands on is in the history;
    candidates' views are then ordered by their observers' first observation too."""
    normalise_instruction: bool = True
    """Collapse runs of whitespace in the instruction to one space (ours); False keeps the text as
    the dataset gives it, as the authors do."""

    def __post_init__(self) -> None:
        if self.layout not in _LAYOUTS:
            raise ValueError(f"PromptConfig.layout: {self.layout!r} is not one of {list(_LAYOUTS)}")
        if self.action_space not in _ACTION_SPACES:
            raise ValueError(f"PromptConfig.action_space: {self.action_space!r} is not one of {list(_ACTION_SPACES)}")
        if not isinstance(self.text_map, bool):
            raise ValueError(f"PromptConfig.text_map: expected a bool, got {self.text_map!r}")
        if self.node_order not in _NODE_ORDERS:
            raise ValueError(f"PromptConfig.node_order: {self.node_order!r} is not one of {list(_NODE_ORDERS)}")
        if not isinstance(self.normalise_instruction, bool):
            raise ValueError(f"PromptConfig.normalise_instruction: expected a bool, got {self.normalise_instruction!r}")
        check_system_prompt(self.system_prompt, "PromptConfig.system_prompt")


def check_system_prompt(value: object, field: str) -> None:
    """ValueError naming ``field`` unless ``value`` is None or a non-empty string free of reserved strings."""
    if value is None:
        return
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{field}: must be a non-empty string or null")
    for reserved in RESERVED_STRINGS:
        if reserved in value:
            raise ValueError(f"{field}: must not contain {reserved!r}")


@dataclass(frozen=True)
class NodeImage:
    """What the image store must compose for one node.

    ``panorama``: the panorama of ``viewpoint`` (visited and current nodes). ``views``: the
    discrete views ``(from_viewpoint, view_index)`` in which the candidate ``viewpoint`` was seen,
    in visit order of the observers, to be placed side by side.
    """

    kind: Literal["panorama", "views"]
    viewpoint: str
    views: tuple[tuple[str, int], ...] = ()


@dataclass(frozen=True)
class PromptNode:
    """One node of the prompt: its prompt index (1..N), viewpoint, type and image."""

    index: int
    viewpoint: str
    kind: NodeKind
    image: NodeImage


@dataclass
class NavPrompt:
    """A built prompt; see the module docstring."""

    text: str
    """Full ChatML text up to and including ``<|im_start|>assistant\\n``."""
    system: str
    user: str
    nodes: list[PromptNode]
    """In placeholder order: the i-th ``<image>`` in ``text`` is ``nodes[i]``."""
    valid_actions: dict[str, str | None]
    """Answer string (without :data:`ANSWER_END`) -> target viewpoint, ``None`` for stop."""
    valid_targets: dict[int, str | None]
    """Prompt index -> target viewpoint for the same actions (0 = stop -> ``None``)."""
    node_distances: np.ndarray
    """(N, N) float64 metres between ``nodes`` (finite; see ``topo_map.UNREACHABLE_DISTANCE_M``)."""
    config: PromptConfig = field(default_factory=PromptConfig)

    @property
    def node_ids_in_action_space(self) -> list[int]:
        """Prompt indices the model may answer, stop (0) first."""
        return list(self.valid_targets)

    @property
    def viewpoints(self) -> list[str]:
        """Node viewpoints in placeholder order."""
        return [node.viewpoint for node in self.nodes]

    def index_of(self, viewpoint: str) -> int:
        """Prompt index of ``viewpoint``; KeyError naming it when it is not a node."""
        for node in self.nodes:
            if node.viewpoint == viewpoint:
                return node.index
        raise KeyError(f"viewpoint {viewpoint!r} is not a node of this prompt")

    def answer_text(self, target: str | None, with_end: bool = True) -> str:
        """The answer for moving to ``target`` (``None`` = stop), plus :data:`ANSWER_END` by default.

        ValueError when ``target`` is not in this prompt's action space.
        """
        if target is None:
            answer = STOP_ANSWER
        else:
            index = self.index_of(target)
            if index not in self.valid_targets:
                raise ValueError(
                    f"viewpoint {target!r} (node {index}) is not in the {self.config.action_space} action space "
                    f"{self.node_ids_in_action_space}"
                )
            answer = NODE_ANSWER_TEMPLATE.format(index=index)
        return answer + ANSWER_END if with_end else answer

    def target_of(self, index: int | None) -> str | None:
        """Viewpoint for a parsed answer index (``None`` for stop); ValueError when not a valid action."""
        if index is None or index not in self.valid_targets:
            raise ValueError(f"answer index {index!r} is not in the action space {self.node_ids_in_action_space}")
        return self.valid_targets[index]

    def distance_matrix(self) -> np.ndarray:
        """(N, N) metres between the nodes in placeholder order (a copy of ``node_distances``)."""
        return self.node_distances.copy()

    def messages(self) -> list[dict[str, str]]:
        """The conversation as chat messages (``tokenizer.apply_chat_template`` gives ``text``)."""
        return [{"role": "system", "content": self.system}, {"role": "user", "content": self.user}]


def chatml(system: str, user: str) -> str:
    """Qwen ChatML for one system and one user turn, ending with the open assistant header.

    The single place the conversation framing is written; identical to Qwen2's chat template
    with ``add_generation_prompt=True``.
    """
    return f"{IM_START}system\n{system}{IM_END}\n{IM_START}user\n{user}{IM_END}\n{IM_START}assistant\n"


def default_system_prompt(config: PromptConfig) -> str:
    """Our system prompt: role, task, context, rules, response format, constraints."""
    if config.layout == "interleaved":
        # Never write the placeholder itself here: every "<image>" in the text is a node image.
        node_form = "Each node appears inside <node></node> as its index i in <idx>i</idx>, followed by its image."
    else:
        node_form = (
            "The images come first, one per node in increasing node index; each node is then written "
            "<node><idx>i</idx></node>."
        )
    if config.action_space == "global":
        action_rule = (
            "- The action space is stop and every node of the map except the current one. A node that "
            "is not next to you is reached along the shortest known path, so you may go back to a "
            "visited node."
        )
    else:
        action_rule = "- The action space is stop and the nodes directly connected to the current node."
    lines = [
        "# Role",
        "You are a navigation agent in an indoor environment. You move between places (nodes) of a "
        "topological map that you build while you explore.",
        "",
        "# Task",
        "Follow the navigation instruction given between <nav> and </nav>. At every step, choose the "
        "node to go to next, or stop when you have reached the place the instruction describes.",
        "",
        "# Context",
        node_form,
        "- historical observation: the nodes you visited before, each shown as a panorama.",
        "- current observation: the node you stand on, shown as a panorama.",
        "- candidate observation: nodes you have seen but not visited; each is shown by the views in "
        "which it was seen from the visited nodes next to it.",
    ]
    if config.text_map:
        lines.append("- map: which nodes are directly connected to each other.")
    lines += [
        "Node indices start at 1; index 0 is reserved for stop.",
        "",
        "# Rules",
        "- Answer with exactly one node index from the action space, or stop.",
        action_rule,
        "- Stop only when you are at the destination the instruction describes.",
        "",
        "# Response format",
        f"{NODE_ANSWER_TEMPLATE} to go to the node with that index, or {STOP_ANSWER} to stop.",
        "",
        "# Constraints",
        "Reply with the answer only: no explanation and no other text.",
    ]
    return "\n".join(lines)


def _node_tag(index: int, with_image: bool) -> str:
    return f"<node><idx>{index}</idx>{IMAGE_PLACEHOLDER if with_image else ''}</node>"


def _text_map(nodes: list[PromptNode], topo_map: TopoMap) -> str:
    index = {node.viewpoint: node.index for node in nodes}
    sentences = []
    for node in nodes:
        linked = sorted(index[nb] for nb in topo_map.neighbours(node.viewpoint) if nb in index)
        if linked:
            noun = "node" if len(linked) == 1 else "nodes"
            sentences.append(f"node {node.index} is connected with {noun} {', '.join(map(str, linked))}")
    return "map:{" + "; ".join(sentences) + "}"


def check_instruction(instruction: str, normalise: bool = True, where: str = "build_prompt") -> str:
    """The instruction as it goes into a prompt (one line unless ``normalise`` is False); errors name ``where``."""
    if not isinstance(instruction, str):
        raise TypeError(f"{where}: instruction must be a str, got {type(instruction).__name__}")
    for reserved in RESERVED_STRINGS:
        if reserved in instruction:
            raise ValueError(f"{where}: instruction contains the reserved string {reserved!r}")
    # R2R instructions carry stray newlines and spaces; one line keeps the prompt stable.
    return " ".join(instruction.split()) if normalise else instruction


def build_prompt(instruction: str, topo_map: TopoMap, config: PromptConfig | None = None) -> NavPrompt:
    """Build the INP for the map's current state; see the module docstring for the layout."""
    config = config or PromptConfig()
    instruction = check_instruction(instruction, config.normalise_instruction)
    current = topo_map.current
    if current is None:
        raise ValueError("build_prompt: the topological map is empty (call TopoMap.update first)")
    by_observation = config.node_order == "first_observation"
    order = topo_map.node_order(by_observation)
    visited = topo_map.visited_by_observation() if by_observation else topo_map.visited
    current_slot = visited[-1]  # == current unless by_observation after a backtrack
    nodes = []
    for i, vp in enumerate(order, start=1):
        if not topo_map.is_visited(vp):
            kind: NodeKind = "candidate"
            image = NodeImage("views", vp, tuple(topo_map.candidate_views(vp, by_observation)))
        else:
            kind = "current" if vp == current_slot else "visited"
            image = NodeImage("panorama", vp)
        nodes.append(PromptNode(i, vp, kind, image))

    interleaved = config.layout == "interleaved"
    history = "".join(_node_tag(n.index, interleaved) for n in nodes if n.kind == "visited")
    here = "".join(_node_tag(n.index, interleaved) for n in nodes if n.kind == "current")
    frontier = "".join(_node_tag(n.index, interleaved) for n in nodes if n.kind == "candidate")
    user = (
        f"<nav>{instruction}</nav>historical observation:{{{history}}};current observation:{{{here}}};"
        f"candidate observation:{{{frontier}}}"
    )
    if config.text_map:
        user += ";" + _text_map(nodes, topo_map)
    if not interleaved:
        user = IMAGE_PLACEHOLDER * len(nodes) + "\n" + user
    system = config.system_prompt if config.system_prompt is not None else default_system_prompt(config)

    if config.action_space == "global":
        # Every node but the one the agent stands on (by viewpoint: under first_observation the
        # current slot may hold another node, which is then a move, and answering the index of
        # the node stood on means stop, as in the authors' agent).
        targets = [n for n in nodes if n.viewpoint != current]
    else:
        adjacent = topo_map.neighbours(current)
        targets = [n for n in nodes if n.viewpoint in adjacent]
    valid_targets: dict[int, str | None] = {STOP_NODE_ID: None}
    valid_actions: dict[str, str | None] = {STOP_ANSWER: None}
    for node in targets:
        valid_targets[node.index] = node.viewpoint
        valid_actions[NODE_ANSWER_TEMPLATE.format(index=node.index)] = node.viewpoint

    text = chatml(system, user)
    if text.count(IMAGE_PLACEHOLDER) != len(nodes):  # the image <-> node contract of the model
        raise ValueError(
            f"build_prompt: {text.count(IMAGE_PLACEHOLDER)} {IMAGE_PLACEHOLDER!r} in the prompt for {len(nodes)} nodes"
        )
    return NavPrompt(
        text=text,
        system=system,
        user=user,
        nodes=nodes,
        valid_actions=valid_actions,
        valid_targets=valid_targets,
        node_distances=topo_map.distance_matrix(order),  # (N, N)
        config=config,
    )


_ANSWER_RE = re.compile(
    r"<\s*stop\s*>|<\s*node\s*>\s*(\d+)\s*(?:<\s*/\s*node\s*>|$|" + re.escape(IM_END) + ")",
    re.IGNORECASE,
)


def parse_answer(text: object) -> int | None:
    """The node index of the first answer in ``text`` (0 for stop), or None if there is none.

    Never raises. Tolerates surrounding text, whitespace inside the tags, case, and a missing
    ``</node>`` at the end of a truncated generation.
    """
    if not isinstance(text, str):
        return None
    match = _ANSWER_RE.search(text)
    if match is None:
        return None
    if match.group(1) is None:
        return STOP_NODE_ID
    return int(match.group(1))


def valid_answer_index(text: object, valid: Mapping[int, object]) -> int | None:
    """:func:`parse_answer` restricted to ``valid`` indices (None when unparseable or invalid)."""
    index = parse_answer(text)
    return index if index is not None and index in valid else None


_AUTHORS_NUMBER_RE = re.compile(r"\b\d+\b")
AUTHORS_MAX_INDEX_DIGITS = 2
"""The authors' parser rejects a first number of 3 or more digits (as stop)."""


def parse_answer_authors(text: object, num_nodes: int) -> int:
    """The authors' reading of a generated answer: a prompt index 1..``num_nodes``, or 0 (stop).

    "stop" anywhere in the text (any case) means stop. Otherwise, if "node" occurs, the first
    whole number anywhere in the text is the answer when it has at most
    :data:`AUTHORS_MAX_INDEX_DIGITS` digits and names a node (0 is stop). Anything else is stop. The
    caller turns the index of the node stood on into stop, as they do. So ``<node>4</node> or <stop>``
    is stop and ``node 6`` is node 6, where :func:`parse_answer` reads node 4 and nothing.
    """
    if not isinstance(text, str):
        return STOP_NODE_ID
    lowered = text.lower()
    if "stop" in lowered or "node" not in lowered:
        return STOP_NODE_ID
    numbers = _AUTHORS_NUMBER_RE.findall(text)
    if not numbers or len(numbers[0]) > AUTHORS_MAX_INDEX_DIGITS:
        return STOP_NODE_ID
    index = int(numbers[0])
    return index if index <= num_nodes else STOP_NODE_ID
