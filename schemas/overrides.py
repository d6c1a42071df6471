"""`--set key=value` overrides of a parameters model: one syntax for every command (DESIGN.md 4.7).

A key is a dotted path into the model (`controller.close_gate`) or any unambiguous suffix of one
(`close_gate`); a value is JSON (`0.6`, `false`, `[1, 2]`), `none`, a comma list or a bare string.
Every override is validated against the model as it is applied, so the error names the first
bad one; an unknown key lists the known ones.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from schemas.errors import HumanEgoError, first_validation_error

M = TypeVar("M", bound=BaseModel)


def leaf_keys(data: dict[str, Any], prefix: str = "") -> list[str]:
    """Every dotted path to a non-dict value of `data` (a model's `model_dump()`)."""
    paths = []
    for key, value in data.items():
        path = f"{prefix}{key}"
        paths += leaf_keys(value, path + ".") if isinstance(value, dict) else [path]
    return paths


def parse_value(raw: str) -> Any:
    if raw.strip().lower() in ("none", "null"):
        return None
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return [part.strip() for part in raw.split(",")] if "," in raw else raw


def apply_overrides(model: M, overrides: Iterable[str]) -> M:
    """`model` with `key=value` overrides applied; an unknown key or a bad value raises."""
    cls = type(model)
    data = model.model_dump()
    leaves = leaf_keys(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise HumanEgoError(f"--set {item!r}: expected key=value")
        matches = [p for p in leaves if p == key or p.endswith("." + key)]
        if len(matches) != 1:
            what = "unknown key" if not matches else f"ambiguous key ({', '.join(matches)})"
            raise HumanEgoError(f"--set {key}: {what}; known keys: {', '.join(leaves)}")
        *parents, leaf = matches[0].split(".")
        node = data
        for part in parents:
            node = node[part]
        node[leaf] = parse_value(raw)
        try:
            cls.model_validate(data)
        except ValidationError as error:
            _, message, _ = first_validation_error(error)
            raise HumanEgoError(f"--set {item}: {message}") from None
    return cls.model_validate(data)
