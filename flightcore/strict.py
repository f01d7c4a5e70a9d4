"""One strict base for every validated configuration, and pydantic's errors as located problems.

Every configuration a user writes (a mission, plant conditions, an airframe, a vehicle model, a sweep, the
controllers' and the EKF's settings) is a :class:`StrictModel` (or a pydantic dataclass with
:data:`STRICT_CONFIG`): an unknown field is an error, not a silently ignored typo, and NaN and infinity are
refused, so that no non-finite number reaches a model or a controller through a file. A model that must not
change after validation also says ``frozen=True`` on its own class (pydantic merges ``model_config``); a field
that legitimately takes infinity says ``allow_inf_nan=True`` with bounds that still refuse NaN.

:func:`field_problems` turns a ``ValidationError`` into :class:`~flightcore.problems.FieldProblem` items
(location as the file spells it, the wording of :func:`flightcore.problems.describe`) for
:func:`flightcore.problems.located` to give lines.
"""

from __future__ import annotations

import re
import types
import typing
from typing import Annotated, Any, Union

from pydantic import BaseModel, ConfigDict, ValidationError

from flightcore.problems import MAX_PROBLEMS, FieldProblem, cut, describe, inline
from flightcore.yaml_safe import Loc

STRICT_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)


class StrictModel(BaseModel):
    """Unknown fields refused, NaN and infinity refused."""

    model_config = STRICT_CONFIG


class FieldProblems(ValueError):
    """Raised from a model validator: problems at locations relative to the model being validated (a check
    across fields names the field to blame, and the file's line of that field is reported)."""

    def __init__(self, problems: list[tuple[Loc, str]]):
        self.problems = problems
        super().__init__(inline(FieldProblem(loc, msg) for loc, msg in problems))


# A model check's message that starts with one of the model's field names blames that field ("inertia_kgm2:
# violates the triangle inequality")
_FIELD_PREFIX = re.compile(r"([A-Za-z_][A-Za-z0-9_]*): (.+)", re.DOTALL)


def field_problems(exc: ValidationError, model: Any = None,
                   limit: int = MAX_PROBLEMS) -> tuple[list[FieldProblem], int]:
    """The problems of the first ``limit`` errors of ``exc`` and how many errors were left out.

    ``model`` is the type that was validated (a model, a dataclass, a discriminated union): with it, a
    union's tag is dropped from the location (it is no key of the file), an unknown field's message lists the
    known ones and a model check that names a field is placed at that field."""
    errors = exc.errors()
    out: list[FieldProblem] = []
    for err in errors[:limit]:
        loc, tp, disc = _walk(model, tuple(err["loc"]))
        kind, ctx = err["type"], err.get("ctx") or {}
        error = ctx.get("error")
        if kind == "value_error" and isinstance(error, FieldProblems):
            out += [FieldProblem((*loc, *rel), cut(msg)) for rel, msg in error.problems]
        elif kind == "union_tag_invalid":
            tag_field = str(ctx.get("discriminator", "'type'")).strip("'")
            out.append(FieldProblem((*loc, tag_field), describe(err)))
        elif kind == "union_tag_not_found":
            out.append(FieldProblem(loc, describe(err, _tags(tp, disc))))
        elif kind == "extra_forbidden":
            parent = _walk(model, tuple(err["loc"])[:-1])[1]
            out.append(FieldProblem(loc, describe(err, tuple(_fields(parent))), at_key=True))
        else:
            message = describe(err)
            blamed = _FIELD_PREFIX.fullmatch(message) if kind == "value_error" else None
            if blamed and blamed[1] in _fields(tp):
                loc, message = (*loc, blamed[1]), blamed[2]
            out.append(FieldProblem(loc, message))
    return out, max(0, len(errors) - limit)


# ---------------------------------------------------------------------------------------------- types
def _fields(tp: Any) -> dict[str, Any]:
    """The fields of a model or a pydantic dataclass ({} for any other type)."""
    fields = getattr(tp, "__pydantic_fields__", None) if isinstance(tp, type) else None
    return fields if isinstance(fields, dict) else {}


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _unwrap(tp: Any, disc: str | None) -> tuple[Any, str | None]:
    """Through ``Annotated`` (keeping a discriminator it names) and ``X | None``."""
    while True:
        if typing.get_origin(tp) is Annotated:
            tp, *meta = typing.get_args(tp)
            disc = next((m.discriminator for m in meta if isinstance(getattr(m, "discriminator", None), str)), disc)
        elif _is_union(tp) and type(None) in typing.get_args(tp):
            rest = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(rest) != 1:
                return tp, disc
            tp = rest[0]
        else:
            return tp, disc


def _tags(tp: Any, disc: str | None) -> tuple[str, ...]:
    """A discriminated union's tags, sorted."""
    if not _is_union(tp) or disc is None:
        return ()
    return tuple(sorted(t for m in typing.get_args(tp) for t in _member_tags(m, disc)))


def _member_tags(member: Any, disc: str) -> tuple[Any, ...]:
    field = _fields(member).get(disc)
    return typing.get_args(_unwrap(field.annotation, None)[0]) if field is not None else ()


def _walk(model: Any, loc: Loc) -> tuple[Loc, Any, str | None]:
    """pydantic's location -> (the location as the file spells it, the type there or None, its discriminator)."""
    tp, disc = model, None
    shown: list[str | int] = []
    for elem in loc:
        tp, disc = _unwrap(tp, disc)
        fields = _fields(tp)
        origin = typing.get_origin(tp)
        if fields:
            field = fields.get(elem) if isinstance(elem, str) else None
            tp, disc = (field.annotation, field.discriminator) if field is not None else (None, None)
        elif _is_union(tp) and disc is not None:
            member = next((m for m in typing.get_args(tp) if elem in _member_tags(m, disc)), None)
            if member is not None:
                tp, disc = member, None
                continue  # the tag pydantic puts after a discriminated union: no key of the file
            tp = None
        elif origin in (list, tuple, set, frozenset) and isinstance(elem, int) and typing.get_args(tp):
            tp = typing.get_args(tp)[0]
        elif origin is dict and len(typing.get_args(tp)) == 2:
            tp = typing.get_args(tp)[1]
        else:
            tp = None
        shown.append(elem)
    tp, disc = _unwrap(tp, disc)
    return tuple(shown), tp, disc
