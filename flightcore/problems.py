"""One way to say what is wrong with a user's file: ``file:line:col: field: message``, the same words everywhere.

Every reader of a user file (missions, plant conditions, airframes, vehicle models, sweeps, parameter files)
reports its problems as :class:`Problem` (rendered ``file:line:col: field: message``; without a line when the
caller has none) and words pydantic's errors with :func:`describe`, so that one mistake reads the same whether
``mpcflight check`` or ``python -m plant`` finds it. A YAML error becomes a Problem through :func:`yaml_problem`.

Needs only PyYAML (no pydantic): ``mpcflight check`` refuses a broken file before it imports the numerical
stack. Turning a pydantic ``ValidationError`` into located problems is ``flightcore.strict.field_problems``.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import yaml
from yaml.nodes import Node

from flightcore.yaml_safe import Loc, YamlLimitError, locate, short_field, short_repr

MAX_PROBLEMS = 100  # reported per file; a list of a million wrong items is one mistake, not a million lines
MESSAGE_CHARS = 600  # one problem's message is cut here (a validator's message may quote the input)
_KEY_CHARS = 40  # an unknown field's name, quoted


def cut(text: str, limit: int = MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters: a message quoting a page of input stays one readable line."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class Problem:
    """One problem of a file, where the user reads it: ``file:line:col: field: message``."""

    file: str
    line: int | None  # 1-based; None: the caller has no line (a mapping, the command line)
    column: int | None  # 1-based; None with the line, or when only the line is known
    field: str  # dotted path, e.g. "trajectory.vertices[2]"; "" for the file as a whole
    message: str

    def __str__(self) -> str:
        where = self.file
        if self.line is not None:
            where += f":{self.line}" + (f":{self.column}" if self.column is not None else "")
        return f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"


@dataclass(frozen=True)
class FieldProblem:
    """A problem at a location inside a document (keys and indexes), before it is given a file and a line."""

    loc: Loc
    message: str
    at_key: bool = False  # an unknown field: its line is its key's, not its value's


def render(problems: Iterable[Problem]) -> str:
    """One line per problem."""
    return "\n".join(str(p) for p in problems)


def inline(problems: Iterable[FieldProblem]) -> str:
    """``field: message; field: message``: problems inside another message (a fault of a list, a model check)."""
    return "; ".join(f"{short_field(p.loc)}: {p.message}" if p.loc else p.message for p in problems)


def located(problems: Iterable[FieldProblem], file: str, root: Node | None = None, prefix: Loc = ()) -> list[Problem]:
    """Each problem at its line in the YAML node tree ``root`` (the document's, or None: no lines), its location
    under ``prefix`` (a block of a larger document: ``("plant",)``), its message cut to one readable line."""
    out = []
    for p in problems:
        loc = (*prefix, *p.loc)
        if root is None:
            out.append(Problem(file, None, None, short_field(loc), cut(p.message)))
            continue
        mark, shown = locate(root, loc, p.at_key)
        out.append(Problem(file, mark.line + 1, mark.column + 1, shown, cut(p.message)))
    return out


def yaml_problem(exc: yaml.YAMLError, file: str) -> Problem:
    """A YAML error (a syntax error, a limit of ``flightcore.yaml_safe``) at its line and column."""
    if isinstance(exc, YamlLimitError):
        mark = exc.problem_mark
        line, col = (mark.line + 1, mark.column + 1) if mark is not None else (1, 1)
        return Problem(file, line, col, exc.field, exc.message)
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark is not None else (1, 1)
        detail = " ".join(str(x) for x in (exc.context, exc.problem) if x)
        if exc.context_mark is not None and mark is not None and exc.context_mark.line != mark.line:
            detail += f" (opened on line {exc.context_mark.line + 1})"
        return Problem(file, line, col, "", f"YAML syntax error: {cut(detail)}")
    return Problem(file, 1, 1, "", f"YAML error: {cut(str(exc))}")


# ---------------------------------------------------------------------------------------------- wording
def suggest(word: Any, choices: Sequence[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices``, or ""."""
    if not isinstance(word, str) or len(word) > 100:  # a list, or a page of text: no name is close to it
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


# What YAML 1.1 reads as text though it looks like a number: an exponent without a dot or without a sign
_EXPONENT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def number_hint(value: Any, integer: bool = False) -> str:
    """How to write ``1e9`` so that YAML reads a number (PyYAML follows YAML 1.1: ``1.0e+9``, not ``1e9``)."""
    if not isinstance(value, str) or not _EXPONENT_TEXT.fullmatch(value.strip()):
        return ""
    text = value.strip()
    number = float(text)
    plain = str(int(number)) if number.is_integer() and abs(number) < 1e16 else repr(number)
    if integer:
        return f": write {plain} (YAML 1.1 reads {text} as text)" if number.is_integer() else ""
    mantissa, _, exponent = text.lower().partition("e")
    mantissa += "0" if mantissa.endswith(".") else ("" if "." in mantissa else ".0")
    spelled = f"{mantissa}e{exponent if exponent[0] in '+-' else '+' + exponent}"
    also = f" or {plain}" if "e" not in plain and len(plain) <= 20 else ""
    return f": write {spelled}{also} (YAML 1.1 reads {text} as text: an exponent needs a dot and a sign)"


def _quoted(text: Any) -> list[str]:
    return re.findall(r"'([^']*)'", str(text or ""))


def describe(err: Mapping[str, Any], known: Sequence[str] = ()) -> str:
    """A pydantic error (one item of ``ValidationError.errors()``) in the file's terms. ``known``: the names
    known where it happened (the fields, for an unknown field; the tags, for a union's missing tag). Values
    are quoted at most ~80 characters (a YAML bomb's value, a page of text) and numbers YAML read as text say
    how to write them."""
    kind, ctx, value = err["type"], err.get("ctx") or {}, err.get("input")
    got = short_repr(value)
    if kind == "missing":
        return "required field missing"
    if kind == "extra_forbidden":
        loc = err.get("loc") or ("?",)
        field = cut(str(loc[-1]), _KEY_CHARS)
        hint = suggest(field, known)
        listed = f"; known fields: {', '.join(known)}" if known and not hint else ""
        return f"unknown field '{field}'{hint}{listed}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        tag_field = (_quoted(ctx.get("discriminator")) or ["type"])[0]
        tags = sorted(_quoted(ctx.get("expected_tags"))) or sorted(known)
        if kind == "union_tag_not_found":
            return f"missing '{tag_field}'" + (f" (one of: {', '.join(tags)})" if tags else "")
        names = [str(e) for e in err.get("loc") or () if isinstance(e, str)]
        what = f"{names[-1]} {tag_field}" if names else tag_field
        tag = ctx.get("tag")
        return f"unknown {what} {short_repr(tag)}{suggest(tag, tags)}; known {tag_field}s: {', '.join(tags)}"
    if kind == "literal_error":
        options = _quoted(ctx.get("expected"))
        return f"must be one of {', '.join(options)}, got {got}{suggest(value, options)}"
    simple = {
        "greater_than": lambda: f"must be > {ctx['gt']:g}, got {got}",
        "greater_than_equal": lambda: f"must be >= {ctx['ge']:g}, got {got}",
        "less_than": lambda: f"must be < {ctx['lt']:g}, got {got}",
        "less_than_equal": lambda: f"must be <= {ctx['le']:g}, got {got}",
        "finite_number": lambda: f"must be a finite number, got {got}",
        "float_type": lambda: f"must be a number, got {got}{number_hint(value)}",
        "float_parsing": lambda: f"must be a number, got {got}{number_hint(value)}",
        "int_type": lambda: f"must be an integer, got {got}{number_hint(value, integer=True)}",
        "int_parsing": lambda: f"must be an integer, got {got}{number_hint(value, integer=True)}",
        "int_from_float": lambda: f"must be a whole number, got {got}",
        "bool_type": lambda: f"must be true or false, got {got}",
        "bool_parsing": lambda: f"must be true or false, got {got}",
        "string_type": lambda: f"must be a string, got {got}",
        "list_type": lambda: f"must be a list, got {got}",
        "tuple_type": lambda: f"must be a list, got {got}",
        "dict_type": lambda: f"must be a mapping, got {got}",
        "model_type": lambda: f"must be a mapping of fields, got {got}",
        "model_attributes_type": lambda: f"must be a mapping of fields, got {got}",
        "dataclass_type": lambda: f"must be a mapping of fields, got {got}",
        "string_pattern_mismatch": lambda: f"must match {ctx.get('pattern', '?')}, got {got}",
        "string_too_short": lambda: "must not be empty",
        "too_short": lambda: _length_message(ctx, value),
        "too_long": lambda: _length_message(ctx, value),
    }
    if kind in simple:
        return simple[kind]()
    if kind == "value_error" and isinstance(ctx.get("error"), ValueError):
        return cut(str(ctx["error"]))
    return cut(str(err.get("msg", kind)).removeprefix("Value error, "))


def _length_message(ctx: Mapping[str, Any], value: Any) -> str:
    lo, hi = ctx.get("min_length"), ctx.get("max_length")
    n = ctx.get("actual_length", len(value) if hasattr(value, "__len__") else "?")
    if lo is not None and lo == hi:
        return f"must have exactly {_items(lo)}, got {n}"
    if lo is not None:
        return f"must have at least {_items(lo)}, got {n}"
    return f"must have at most {_items(hi)}, got {n}"


def _items(n: Any) -> str:
    return f"{n} item" if n == 1 else f"{n} items"
