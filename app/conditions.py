"""Feedback conditions: rating with n classes, or pairwise preference."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, computed_field, model_validator

from app.models import class_count
from app.vocabulary import condition_name

DEFAULT_CLASS_LABELS: dict[int, list[str]] = {
    2: ["bad", "good"],
    3: ["bad", "neutral", "good"],
    4: ["very bad", "bad", "good", "very good"],
    5: ["very bad", "bad", "neutral", "good", "very good"],
    6: ["very bad", "bad", "slightly bad", "slightly good", "good", "very good"],
}
MAX_CLASSES = 10
MAX_CLASS_LABEL = 200  # characters: a label is a word or two on a button


class RatingCondition(BaseModel):
    """Rate one clip on n ordered classes, worst first: its labels are its classes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["rating"] = "rating"  # pydantic's discriminator needs the literal: FeedbackKind.rating
    class_labels: tuple[str, ...]

    @model_validator(mode="before")
    @classmethod
    def _labels_from_count(cls, data: Any) -> Any:
        """`n_classes` alone takes the default labels; beside labels it must count them."""
        if not isinstance(data, dict) or "n_classes" not in data:
            return data
        data = dict(data)
        n = data.pop("n_classes")
        if not isinstance(n, int) or isinstance(n, bool) or not 2 <= n <= MAX_CLASSES:
            raise ValueError(f"n_classes must be a whole number from 2 to {MAX_CLASSES}, not {n!r}")
        labels = data.get("class_labels") or DEFAULT_CLASS_LABELS.get(n) or [f"class {i + 1}" for i in range(n)]
        if len(labels) != n:
            raise ValueError(f"{n} classes need {n} labels, got {len(labels)}")
        data["class_labels"] = labels
        return data

    @model_validator(mode="after")
    def _labels(self) -> RatingCondition:
        if not 2 <= len(self.class_labels) <= MAX_CLASSES:
            raise ValueError(f"a rating needs 2 to {MAX_CLASSES} class labels, got {len(self.class_labels)}")
        if any(not label.strip() for label in self.class_labels):
            raise ValueError("class labels must not be empty")
        if any(len(label) > MAX_CLASS_LABEL for label in self.class_labels):
            raise ValueError(f"class labels must be at most {MAX_CLASS_LABEL} characters each")
        return self

    @computed_field  # type: ignore[prop-decorator]
    @property
    def n_classes(self) -> int:
        """Shown beside the labels (`shown_conditions`), never stored (`dump_conditions`)."""
        n = class_count(self.kind, self.class_labels)
        assert n is not None
        return n

    @property
    def name(self) -> str:
        return condition_name(self.kind, self.n_classes)


class PreferenceCondition(BaseModel):
    """Compare two clips and say which is better (the PbRL baseline)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["preference"] = "preference"  # FeedbackKind.preference

    @property
    def name(self) -> str:
        return condition_name(self.kind, None)


Condition = Annotated[RatingCondition | PreferenceCondition, Field(discriminator="kind")]
AnyCondition = RatingCondition | PreferenceCondition
_conditions = TypeAdapter(list[Condition])


def parse_conditions(raw: list[dict]) -> list[RatingCondition | PreferenceCondition]:
    """Validate an experiment's `conditions` JSON (raises pydantic.ValidationError)."""
    return _conditions.validate_python(raw)


def dump_conditions(conditions: list[RatingCondition | PreferenceCondition]) -> list[dict]:
    """The conditions as the experiment stores them: a rating's labels, not their count."""
    return [c.model_dump(mode="json", exclude={"n_classes"}) for c in conditions]


def shown_conditions(raw: list[dict]) -> list[dict]:
    """An experiment's stored conditions as its readers get them (the API, the dataset card): a
    rating's `n_classes` beside its labels."""
    return [c.model_dump(mode="json") for c in parse_conditions(raw)]
