"""Validated documents: subject documents and typed configurations share one strict base.

A :class:`StrictModel` is frozen, closed to unknown keys and strict about types (a string is
not a number, a boolean is not a number). Loading one that fails raises a
:class:`DocumentError` listing every problem as ``(field, message)``, the field named by its
path (``placement.x_m``) and, for ranges, the allowed range with its unit.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic.fields import FieldInfo


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes (hex): how trials, model cards and scans name the file they used."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def bounded(lo: float, hi: float, unit: str, description: str, safer: str | None = None, **kwargs: Any) -> Any:
    """A field constrained to ``lo ≤ value ≤ hi`` (``unit`` is shown in error messages). A safety
    limit says which way is safer (``safer``: ``"lower"`` or ``"higher"``), so that a change can
    only ever tighten it."""
    extra = {"unit": unit, **({"safer": safer} if safer else {})}
    return Field(ge=lo, le=hi, description=f"{description} [{unit}]", json_schema_extra=extra, **kwargs)


class DocumentError(ValueError):
    """A document failed validation. ``problems`` lists ``(field, message)`` pairs."""

    def __init__(self, source: str, problems: list[tuple[str, str]]):
        self.source = source
        self.problems = problems
        lines = "\n".join(f"  - {message}" for _, message in problems)
        super().__init__(f"invalid {source}:\n{lines}")


class StrictModel(BaseModel):
    """Strict, frozen, closed to unknown keys; loads with field-naming errors."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)
    document_error: ClassVar[type[DocumentError]] = DocumentError
    document_kind: ClassVar[str] = "document"

    @classmethod
    def from_dict(cls, document: Any, source: str | None = None) -> Self:
        """Validate a parsed document; raises ``cls.document_error``."""
        try:
            return cls.model_validate(document)
        except ValidationError as error:
            problems = [_describe(e, cls) for e in error.errors()]
            raise cls.document_error(source or cls.document_kind, problems) from None

    @classmethod
    def from_json(cls, text: str | bytes, source: str | None = None) -> Self:
        """Validate a JSON document (JSON arrays are accepted for tuples); raises
        ``cls.document_error``."""
        try:
            json.loads(text)
        except json.JSONDecodeError as error:
            raise cls.document_error(
                source or cls.document_kind, [("(document)", f"not valid JSON: {error}")]
            ) from None
        try:
            return cls.model_validate_json(text)
        except ValidationError as error:
            problems = [_describe(e, cls) for e in error.errors()]
            raise cls.document_error(source or cls.document_kind, problems) from None

    @classmethod
    def from_file(cls, path: str | Path) -> Self:
        """Validate a JSON file; raises ``cls.document_error``."""
        path = Path(path)
        return cls.from_json(path.read_text(), source=f"{cls.document_kind} {path.name}")


def _field_info(model: type[BaseModel], loc: tuple) -> FieldInfo | None:
    info = None
    for part in loc:
        if not isinstance(part, str) or model is None or part not in model.model_fields:
            return None
        info = model.model_fields[part]
        annotation = info.annotation
        model = annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None
    return info


def _bounds(info: FieldInfo | None) -> tuple[Any, Any, str]:
    lo = hi = None
    for meta in info.metadata if info else ():
        lo = getattr(meta, "ge", lo)
        hi = getattr(meta, "le", hi)
    extra = info.json_schema_extra if info and isinstance(info.json_schema_extra, dict) else {}
    return lo, hi, str(extra.get("unit", ""))


def _describe(error: dict, model: type[BaseModel]) -> tuple[str, str]:
    loc = tuple(error["loc"])
    field = ".".join(str(part) for part in loc) or "(document)"
    kind, value = error["type"], error.get("input")
    info = _field_info(model, loc)
    if kind == "extra_forbidden":
        parent = _field_info(model, loc[:-1]) if len(loc) > 1 else None
        owner = parent.annotation if parent is not None else model
        allowed = ", ".join(owner.model_fields) if isinstance(owner, type) and issubclass(owner, BaseModel) else "?"
        return field, f"{field}: unknown field (allowed fields: {allowed})"
    if kind == "missing":
        return field, f"{field}: required field is missing"
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        lo, hi, unit = _bounds(info)
        return field, f"{field} = {value!r} is out of range; allowed {lo} ≤ {loc[-1]} ≤ {hi} {unit}".rstrip()
    if kind == "value_error":
        message = str(error["msg"]).removeprefix("Value error, ")
        named = message.split(" ", 1)[0]  # validators start their message with the field
        return (named if not loc or named.startswith(field + ".") else field), message
    expected = error["msg"]
    if kind.endswith("_type") and info is not None:
        lo, hi, unit = _bounds(info)
        if lo is not None:
            expected += f" between {lo} and {hi} {unit}".rstrip()
    return field, f"{field}: {expected} (got {value!r} of type {type(value).__name__})"
