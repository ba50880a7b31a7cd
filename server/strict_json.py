"""Request bodies as strict JSON (RFC 8259): NaN, Infinity and -Infinity, which Python's parser
takes by default, are refused with the place they stood, so no route stores a number that JSON,
FHIR and the databases cannot carry."""

from __future__ import annotations

import json
from typing import Any


class NotJson(ValueError):
    """The body is not JSON text (or not UTF-8)."""


class NotANumber(ValueError):
    """The body is JSON text with NaN or an infinity in it: ``faults`` is ``[(where, text)]``,
    ``where`` a path from ``root`` (``QuestionnaireResponse.item[2].answer[0].valueDecimal``)."""

    def __init__(self, faults: list[tuple[str, str]]):
        super().__init__("; ".join(f"{where}: {text} is not a JSON number" for where, text in faults))
        self.faults = faults


class _Constant:
    """Where the parser met NaN, Infinity or -Infinity (so the fault can be located)."""

    def __init__(self, text: str):
        self.text = text


def loads(body: bytes, root: str) -> Any:
    """``body`` parsed; :class:`NotJson` or :class:`NotANumber` (paths start at ``root``)."""
    try:
        value = json.loads(body, parse_constant=_Constant)
    except (ValueError, UnicodeDecodeError):
        raise NotJson("the body is not JSON") from None
    faults = list(_constants(value, root))
    if faults:
        raise NotANumber(faults)
    return value


def _constants(value: Any, where: str):
    if isinstance(value, _Constant):
        yield where, value.text
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _constants(item, f"{where}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _constants(item, f"{where}[{i}]")
