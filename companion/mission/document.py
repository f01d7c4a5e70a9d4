"""A mission file as a YAML document: read, within the YAML limits, free of duplicate keys, a mapping.

Everything here needs only PyYAML, so that ``mpcflight check`` refuses a broken or hostile file (a syntax error,
a YAML bomb, 500 levels of nesting) before it imports the schema's numerical stack (pydantic, NumPy, SciPy):
the refusal costs the interpreter's start and nothing more. The problems are ``flightcore.problems.Problem``
(file, line, column, field), as every file reader's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from flightcore.problems import MAX_PROBLEMS, Problem, cut, render, yaml_problem
from flightcore.yaml_safe import load_with_nodes

__all__ = ["MAX_PROBLEMS", "MissionDocument", "MissionError", "Problem", "cut", "load_document", "load_nodes",
           "read_document"]


class MissionError(ValueError):
    """A mission file that cannot be used; ``problems`` lists every one, each with line, column and field
    (at most MAX_PROBLEMS, then one that counts the rest)."""

    def __init__(self, problems: list[Problem], omitted: int = 0):
        ordered = sorted(problems, key=lambda p: (p.line or 0, p.column or 0, p.field))
        omitted += max(0, len(ordered) - MAX_PROBLEMS)
        if omitted:
            last = ordered[min(MAX_PROBLEMS, len(ordered)) - 1]
            ordered = [*ordered[:MAX_PROBLEMS],
                       Problem(last.file, last.line, last.column, "", f"and {omitted} more problems not shown")]
        self.problems = ordered
        super().__init__(render(self.problems))


@dataclass(frozen=True)
class MissionDocument:
    """A mission file's YAML: the node tree (for line numbers), the data (a mapping) and where it came from."""

    root: yaml.Node
    data: dict[str, Any]
    source: str


def load_nodes(text: str, source: str) -> tuple[yaml.Node | None, Any]:
    """The node tree and the data, within the YAML limits (flightcore.yaml_safe); MissionError otherwise."""
    try:
        return load_with_nodes(text)
    except yaml.YAMLError as exc:  # a syntax error, or over a limit (depth, expanded size): at its line
        raise MissionError([yaml_problem(exc, source)]) from None


def _check_duplicates(node: yaml.Node, found: list[tuple[yaml.Node, str]], seen: set[int] | None = None) -> None:
    """Duplicate keys anywhere; each node is visited once (aliases share nodes: a tree of anchors is not walked
    as the expanded tree it stands for)."""
    seen = set() if seen is None else seen
    if id(node) in seen:
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        keys: dict[Any, yaml.Node] = {}
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode):
                if key.value in keys:
                    first = keys[key.value].start_mark.line + 1
                    found.append((key, f"duplicate key '{cut(key.value, 40)}' (first given on line {first})"))
                else:
                    keys[key.value] = key
            _check_duplicates(value, found, seen)
    elif isinstance(node, yaml.SequenceNode):
        for item in node.value:
            _check_duplicates(item, found, seen)


def load_document(text: str, source: str = "<string>") -> MissionDocument:
    """The mission YAML as a document; MissionError naming ``source``, line and column otherwise."""
    root, data = load_nodes(text, source)
    if root is None or data is None:
        raise MissionError(
            [Problem(source, 1, 1, "", "the file is empty: a mission needs at least name and trajectory")]
        )
    if not isinstance(data, dict):
        mark = root.start_mark
        raise MissionError([Problem(source, mark.line + 1, mark.column + 1, "", "a mission must be a mapping")])
    duplicates: list[tuple[yaml.Node, str]] = []
    _check_duplicates(root, duplicates)
    if duplicates:
        raise MissionError(
            [Problem(source, n.start_mark.line + 1, n.start_mark.column + 1, "", msg) for n, msg in duplicates]
        )
    return MissionDocument(root, data, source)


def read_document(path: str | Path) -> MissionDocument:
    """The mission file at ``path`` as a document (an unreadable file is a MissionError too)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError([Problem(str(p), 1, 1, "", f"cannot read the mission file: {exc}")]) from None
    return load_document(text, str(p))
