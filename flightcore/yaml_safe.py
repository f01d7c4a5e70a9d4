"""YAML from users' files, with limits: every YAML reader of a user file (missions, conditions, airframes,
vehicle models, sweeps, parameter files) loads through here.

PyYAML's ``safe_load`` is safe from code execution but not from size: aliases share nodes, so ten lines of
nested anchors expand to a billion values for anything that walks the data (a validator, an error message's
repr), and its composer recurses once per nesting level, so a 1 KB file of ``[[[[...`` is a RecursionError.
:class:`GuardedLoader` composes as ``yaml.SafeLoader`` does and refuses, before composing further and with the
mark of the offending node:

* nesting deeper than :data:`MAX_DEPTH` levels, counted through aliases (an alias puts its anchor's depth at
  its own place);
* more than :data:`MAX_NODES` values once aliases are expanded (each anchored node's expanded size is
  remembered, an alias adds it), so nothing downstream can be made to walk more than that;
* an alias or a list/mapping used as a mapping key, and an alias to a node that contains it (a cycle).

Each check costs O(1) per parsed event: the limits hold in time and memory whatever the file. The refusal is a
:class:`YamlLimitError`, a ``yaml.MarkedYAMLError`` (callers' ``except yaml.YAMLError`` still catch it) that
names the field (``trajectory.vertices[2]``) and the line.
"""

from __future__ import annotations

import reprlib
from typing import IO, Any

import yaml
from yaml.events import AliasEvent, CollectionStartEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

MAX_DEPTH = 64  # a mission nests 5 levels; nothing real comes near this, and it is far from the recursion limit
MAX_NODES = 1_000_000  # expanded values; a 5,000-waypoint mission has ~25,000
_FIELD_CHARS = 80  # a displayed field path (a 500-level nesting) is cut to this
_KEY_CHARS = 40  # one key in a displayed path

Loc = tuple[str | int, ...]


class YamlLimitError(yaml.MarkedYAMLError):
    """A document over a limit or with a key that cannot be one; ``field`` is the dotted path of the node."""

    def __init__(self, message: str, field: str, mark: yaml.Mark | None) -> None:
        super().__init__(problem=f"{field}: {message}" if field else message, problem_mark=mark)
        self.message = message
        self.field = field


class GuardedLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with the limits of this module, checked node by node while composing."""

    def __init__(self, stream: str | bytes | IO[Any]) -> None:
        super().__init__(stream)
        self._path: list[str | int] = []  # keys and indexes from the root to the node being composed
        self._heights: list[int] = []  # per open node: the tallest child so far (levels below it)
        self._total = 0  # nodes composed so far, aliases counted at their anchor's expanded size
        self._expanded: dict[int, tuple[int, int]] = {}  # id(anchored node) -> (expanded size, height)

    def _refuse(self, message: str, mark: yaml.Mark | None) -> YamlLimitError:
        return YamlLimitError(message, short_field(tuple(self._path)), mark)

    def _count(self, n: int, mark: yaml.Mark | None, alias: str | None = None) -> None:
        self._total += n
        if self._total > MAX_NODES:
            why = f"alias *{alias} expands to {n:,} values: " if alias is not None else ""
            raise self._refuse(f"{why}the document holds more than {MAX_NODES:,} values (a YAML bomb?)", mark)

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        """Compose one node after checking its key position, depth and expanded size (PyYAML's own, else)."""
        is_key = isinstance(parent, MappingNode) and index is None
        event = self.peek_event()
        if is_key and isinstance(event, AliasEvent | CollectionStartEvent):
            what = "an alias" if isinstance(event, AliasEvent) else "a list or mapping"
            raise self._refuse(f"a mapping key must be a plain name, not {what}", event.start_mark)
        if not is_key and parent is not None:
            self._path.append(index if isinstance(index, int) else _key_text(index))
        try:
            return self._compose_checked(parent, index, event)
        finally:
            if not is_key and parent is not None:
                self._path.pop()

    def _compose_checked(self, parent: Node | None, index: Any, event: yaml.Event) -> Node:
        if isinstance(event, AliasEvent):
            target = self.anchors.get(event.anchor)
            if target is not None:  # an undefined alias is PyYAML's error
                if id(target) not in self._expanded:
                    raise self._refuse(f"alias *{event.anchor} is inside its own anchor (a cycle)", event.start_mark)
                size, height = self._expanded[id(target)]
                self._count(size, event.start_mark, event.anchor)
                self._check_depth(len(self._heights) + height, event.start_mark, event.anchor)
                if self._heights:
                    self._heights[-1] = max(self._heights[-1], height)
            return super().compose_node(parent, index)
        self._check_depth(len(self._heights) + 1, event.start_mark)
        before = self._total
        self._count(1, event.start_mark)
        self._heights.append(0)
        try:
            node = super().compose_node(parent, index)
        finally:
            below = self._heights.pop()
        height = below + 1
        if self._heights:
            self._heights[-1] = max(self._heights[-1], height)
        if event.anchor is not None:
            self._expanded[id(node)] = (self._total - before, height)
        return node

    def _check_depth(self, depth: int, mark: yaml.Mark | None, alias: str | None = None) -> None:
        if depth > MAX_DEPTH:
            why = f"alias *{alias} nests {depth} levels deep here: " if alias is not None else ""
            raise self._refuse(f"{why}nested deeper than {MAX_DEPTH} levels", mark)


def _key_text(node: Any) -> str:
    return node.value if isinstance(node, ScalarNode) else "?"


def safe_load(stream: str | bytes | IO[Any]) -> Any:
    """``yaml.safe_load`` within the limits (raises YamlLimitError, a yaml.YAMLError, beyond them)."""
    return load_with_nodes(stream)[1]


def load_with_nodes(stream: str | bytes | IO[Any]) -> tuple[Node | None, Any]:
    """The document's node tree (for line numbers) and its data, within the limits; (None, None) if empty."""
    loader = GuardedLoader(stream)
    try:
        root = loader.get_single_node()
        return root, (loader.construct_document(root) if root is not None else None)
    finally:
        loader.dispose()


# ---------------------------------------------------------------------------------------------- messages
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 3, 4, 4, 4, 4
_REPR.maxstring, _REPR.maxlong, _REPR.maxother = 60, 40, 40


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters, without ever building the whole repr of a huge value."""
    text = _REPR.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def dotted(loc: Loc) -> str:
    """``("trajectory", "vertices", 2)`` -> ``trajectory.vertices[2]``, each key cut to a readable length."""
    out = ""
    for elem in loc:
        if isinstance(elem, int):
            out += f"[{elem}]"
        else:
            text = str(elem) if len(str(elem)) <= _KEY_CHARS else str(elem)[: _KEY_CHARS - 3] + "..."
            out += f".{text}" if out else text
    return out


def short_field(loc: Loc) -> str:
    """The dotted path, its middle cut when long (500 levels of nesting must not make a 2 KB line)."""
    text = dotted(loc)
    if len(text) <= _FIELD_CHARS:
        return text
    half = (_FIELD_CHARS - 5) // 2
    return f"{text[:half]}[...]{text[-half:]}"


def _key_matches(key: Node, elem: str | int) -> bool:
    if not isinstance(key, ScalarNode):
        return False
    if key.value == elem:
        return True
    return not isinstance(elem, str) and key.value.lower() == str(elem).lower()  # a 1: or true: key


def locate(root: Node, loc: Loc, at_key: bool = False) -> tuple[yaml.Mark, str]:
    """Walk the YAML nodes along a validator's location (keys and indexes); returns the best mark and the
    displayed field path. A scalar points at its value (at its key if ``at_key``: an unknown field), a block at
    the key that opens it; a location the file does not spell out stops at the closest node there is."""
    node: Node = root
    mark = root.start_mark
    shown: list[str | int] = []
    for i, elem in enumerate(loc):
        last = i == len(loc) - 1
        if isinstance(node, MappingNode):
            pair = next((kv for kv in node.value if _key_matches(kv[0], elem)), None)
            if pair is not None:
                shown.append(elem)
                key, node = pair
                scalar = not isinstance(node, MappingNode | SequenceNode)
                mark = node.start_mark if scalar and not at_key else key.start_mark
                if scalar and not last:
                    break
                continue
            shown.extend(loc[i:])  # absent: a missing field, or a default the file did not spell out
            break
        elif isinstance(node, SequenceNode) and isinstance(elem, int) and 0 <= elem < len(node.value):
            shown.append(elem)
            node = node.value[elem]
            mark = node.start_mark
        else:
            break
    return mark, short_field(tuple(shown))
