"""Questionnaires defined as data: JSON files in app/questionnaires/, validated on load."""

from __future__ import annotations

import json
import re
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.errors import ErrorCode, Invalid, NotFound

QUESTIONNAIRE_DIR = Path(__file__).resolve().parent / "questionnaires"
_NAME = re.compile(r"^[a-z0-9][a-z0-9-]{0,99}$")


class _Item(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(pattern=r"^[a-z0-9_]+$")
    prompt: str = Field(min_length=1)
    required: bool = True


class LikertItem(_Item):
    kind: Literal["likert"]
    scale_min: int = 1
    scale_max: int = 7
    anchors: tuple[str, str]  # what the lowest and the highest point mean

    @model_validator(mode="after")
    def _scale(self) -> LikertItem:
        if self.scale_max <= self.scale_min:
            raise ValueError("scale_max must be above scale_min")
        return self


class ChoiceItem(_Item):
    kind: Literal["choice"]
    # "conditions" lists the experiment's own conditions (e.g. rating / preference), plus
    # any fixed options, such as "no difference".
    options: tuple[str, ...] = ()
    include_conditions: bool = False

    @model_validator(mode="after")
    def _options(self) -> ChoiceItem:
        if not self.options and not self.include_conditions:
            raise ValueError("a choice item needs options or include_conditions")
        return self


class TextItem(_Item):
    kind: Literal["text"]
    required: bool = False
    max_length: int = 2000


Item = Annotated[LikertItem | ChoiceItem | TextItem, Field(discriminator="kind")]


class Questionnaire(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str
    title: str
    intro: str = ""
    items: tuple[Item, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_ids(self) -> Questionnaire:
        ids = [item.id for item in self.items]
        if len(ids) != len(set(ids)):
            raise ValueError("item ids must be unique")
        return self


def available() -> list[str]:
    return sorted(p.stem for p in QUESTIONNAIRE_DIR.glob("*.json"))


@cache
def load(name: str) -> Questionnaire:
    """The questionnaire named `name` (a file in app/questionnaires/), validated."""
    if not _NAME.match(name) or not (QUESTIONNAIRE_DIR / f"{name}.json").is_file():
        raise NotFound(f"unknown questionnaire {name!r}")
    data = json.loads((QUESTIONNAIRE_DIR / f"{name}.json").read_text(encoding="utf-8"))
    questionnaire = Questionnaire.model_validate(data)
    if questionnaire.id != name:
        raise ValueError(f"{name}.json has id {questionnaire.id!r}")
    return questionnaire


def options_for(item: ChoiceItem, condition_names: list[str]) -> list[str]:
    return (list(condition_names) if item.include_conditions else []) + list(item.options)


def validate_answers(
    questionnaire: Questionnaire, answers: dict[str, Any], *, condition_names: list[str]
) -> dict[str, Any]:
    """The answers, checked item by item; Invalid lists every problem at once, and says in its
    `fields` which item each is about (code answer_required or answer_invalid)."""
    known = {item.id for item in questionnaire.items}
    problems = [f"unknown item {key!r}" for key in answers if key not in known]
    fields: dict[str, dict[str, str]] = {}

    def refuse(item_id: str, code: ErrorCode, message: str) -> None:
        problems.append(f"{item_id}: {message}")
        fields[item_id] = {"code": code.value, "message": message}

    clean: dict[str, Any] = {}
    for item in questionnaire.items:
        value = answers.get(item.id)
        if value is None or value == "":
            if item.required:
                refuse(item.id, ErrorCode.answer_required, "an answer is required")
            continue
        if isinstance(item, LikertItem):
            if isinstance(value, bool) or not isinstance(value, int) or not item.scale_min <= value <= item.scale_max:
                message = f"choose a whole number from {item.scale_min} to {item.scale_max}"
                refuse(item.id, ErrorCode.answer_invalid, message)
                continue
        elif isinstance(item, ChoiceItem):
            if value not in options_for(item, condition_names):
                refuse(item.id, ErrorCode.answer_invalid, "choose one of the options")
                continue
        else:
            if not isinstance(value, str) or len(value) > item.max_length:
                refuse(item.id, ErrorCode.answer_invalid, f"text of at most {item.max_length} characters")
                continue
        clean[item.id] = value
    if problems:
        raise Invalid("; ".join(problems), code=ErrorCode.invalid_answers, fields=fields)
    return clean
