"""Hostile YAML for the file fuzzers (tests/mpcflight/test_fuzz_mission.py,
tests/mpcflight/test_fuzz_vehicle_files.py): flow-style values that are anchor chains (bombs when long and wide),
deep nesting (direct or through aliases), long lists, cycles and aliases or collections used as keys, placed
anywhere in a real document."""

from __future__ import annotations

import copy
from typing import Any

import yaml
from hypothesis import strategies as st

from tests.fuzz_support import tree_paths

_PLACEHOLDER = "@@HOSTILE@@"


def _items(width: int, item: str) -> str:
    return ", ".join([item] * width)


@st.composite
def hostile_value(draw: st.DrawFn) -> str:
    """One flow-style YAML value (anchors named uniquely per draw, so two in a document do not collide)."""
    tag = "h" + str(draw(st.integers(0, 10**6)))
    kind = draw(st.sampled_from(["chain", "map_chain", "deep", "long", "cycle", "key", "alias_depth"]))
    if kind == "chain":  # lists of aliases to the list before: width**levels when expanded
        levels, width = draw(st.integers(1, 10)), draw(st.integers(1, 12))
        parts = [f"&{tag}x0 [{_items(width, 'lol')}]"]
        parts += [f"&{tag}x{i} [{_items(width, f'*{tag}x{i - 1}')}]" for i in range(1, levels)]
        return f"[{', '.join(parts)}, *{tag}x{levels - 1}]"
    if kind == "map_chain":  # mappings whose values alias the mapping before
        levels, width = draw(st.integers(1, 10)), draw(st.integers(1, 8))
        keys = [f"k{j}" for j in range(width)]
        parts = [f"&{tag}m0 {{{', '.join(f'{k}: 1' for k in keys)}}}"]
        parts += [f"&{tag}m{i} {{{', '.join(f'{k}: *{tag}m{i - 1}' for k in keys)}}}" for i in range(1, levels)]
        return f"[{', '.join(parts)}]"
    if kind == "deep":
        depth = draw(st.integers(1, 600))
        if draw(st.booleans()):
            return "[" * depth + "1" + "]" * depth
        return "{a: " * depth + "1" + "}" * depth
    if kind == "long":
        item = draw(st.sampled_from(["1.0", "[1.0, 2.0, 3.0]", "x", "{a: 1}"]))
        return f"[{_items(draw(st.integers(0, 2000)), item)}]"
    if kind == "cycle":
        return draw(st.sampled_from([f"&{tag} [1, *{tag}]", f"&{tag} {{a: *{tag}}}", f"&{tag} [[[*{tag}]]]"]))
    if kind == "key":
        return draw(st.sampled_from([f"[&{tag} {{a: 1}}, {{? *{tag} : 1}}]", f"[&{tag} a, {{*{tag} : 1}}]",
                                     "{? [1, 2] : 3}", "{? {a: 1} : 3}"]))
    levels = draw(st.integers(1, 120))  # alias_depth: shallow in the text, deep through the aliases
    parts = [f"&{tag}d0 {{v: 1}}"] + [f"&{tag}d{i} {{v: *{tag}d{i - 1}}}" for i in range(1, levels)]
    return f"[{', '.join(parts)}]"


@st.composite
def with_hostile_values(draw: st.DrawFn, doc: dict[str, Any]) -> str:
    """The document as YAML text with one to three values replaced by (or keys added holding) hostile ones."""
    doc = copy.deepcopy(doc)
    count = draw(st.integers(1, 3))
    for _ in range(count):
        path = draw(st.sampled_from([p for p in tree_paths(doc) if p]))
        parent: Any = doc
        for key in path[:-1]:
            parent = parent[key]
        if isinstance(parent, dict) and draw(st.booleans()):
            parent[draw(st.sampled_from(["zz_extra", "plant", "params", "wind"]))] = _PLACEHOLDER
        else:
            parent[path[-1]] = _PLACEHOLDER
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    while f"'{_PLACEHOLDER}'" in text:
        text = text.replace(f"'{_PLACEHOLDER}'", draw(hostile_value()), 1)
    return text


HEAD = "name: hostile\ntrajectory: {type: hover, position_enu_m: [0, 0, 1], duration_s: 2}\n"


# ------------------------------------------------------------------------------ hostile documents, by hand
def list_bomb(levels: int = 8, width: int = 9, key: str = "x", use: str = "description: *LAST") -> str:
    """Billion laughs: ``levels`` lists of ``width`` aliases to the one before, the last one used as a value."""
    lines = [f"{key}0: &a0 [{', '.join(['lol'] * width)}]"]
    lines += [f"{key}{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n" + use.replace("LAST", f"a{levels - 1}") + "\n"


def map_bomb(levels: int = 9, width: int = 5) -> str:
    """Nested mappings whose values are aliases to the level before (walked expanded, they are ``width**levels``)."""
    keys = "abcdefghijklmnop"[:width]
    lines = [f"k0: &k0 {{{', '.join(f'{c}: 1' for c in keys)}}}"]
    lines += [f"k{i}: &k{i} {{{', '.join(f'{c}: *k{i - 1}' for c in keys)}}}" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def key_bomb(levels: int = 9, width: int = 5) -> str:
    """The anchors used as mapping keys (``? *k``), each level keyed by the one before."""
    lines = ["k0: &k0 {a: 1, b: 2, c: 3, d: 4, e: 5}"]
    lines += [f"k{i}: &k{i} {{{', '.join(f'? *k{i - 1} : {j}' for j in range(width))}}}" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def merge_bomb(levels: int = 10, width: int = 5) -> str:
    """Merge keys (``<<: [*k, *k, ...]``): PyYAML's constructor copies the merged pairs, level by level."""
    lines = ["k0: &k0 {a: 1, b: 2, c: 3, d: 4, e: 5}"]
    lines += [f"k{i}: &k{i} {{<<: [{', '.join([f'*k{i - 1}'] * width)}]}}" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def deep(kind: str, depth: int = 500) -> str:
    """A value nested ``depth`` levels: flow lists, flow mappings or block lists (~1 KB)."""
    if kind == "list":
        return "[" * depth + "1" + "]" * depth
    if kind == "map":
        return "{a: " * depth + "1" + "}" * depth
    return "\n" + "- " * depth + "1"  # "- - - - 1": block lists in block lists


def alias_chain(levels: int = 100) -> str:
    """Shallow in the text, deep through aliases: each anchor holds the one before."""
    lines = ["c0: &c0 {v: 1}"] + [f"c{i}: &c{i} {{v: *c{i - 1}}}" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


MISSION_BOMBS = {
    "value bomb, 8 levels of 9": HEAD + list_bomb(8, 9),
    "value bomb in the plant block": HEAD + list_bomb(8, 9, use="plant: {wind: {mean_ned_mps: *LAST}}"),
    "mapping bomb, 9 levels of 5": HEAD + map_bomb(9, 5),
    "anchors as keys, 9 levels": HEAD + key_bomb(9, 5),
    "merge-key bomb, 10 levels": HEAD + merge_bomb(10, 5),
    "10 levels of 10": HEAD + list_bomb(10, 10),
}
MISSION_DEEP = {
    "500 nested lists in a value": HEAD.replace("[0, 0, 1]", deep("list")),
    "500 nested mappings in a value": HEAD + "controller: " + deep("map") + "\n",
    "500 nested block lists": HEAD + "description:" + deep("block") + "\n",
    "500 nested lists in the plant block": HEAD + "plant: {wind: " + deep("list") + "}\n",
    "deep through an alias chain": HEAD + alias_chain(100),
    "a cycle": HEAD + "description: &c [1, *c]\n",
}

