"""Feedback conditions: rating with n classes, or pairwise preference."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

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
    """Rate one clip on n ordered classes, worst first."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["rating"] = "rating"  # pydantic's discriminator needs the literal: FeedbackKind.rating
    n_classes: int = Field(ge=2, le=MAX_CLASSES)
    class_labels: tuple[str, ...] = ()

    @model_validator(mode="after")
    def _labels(self) -> RatingCondition:
        if not self.class_labels:
            labels = DEFAULT_CLASS_LABELS.get(self.n_classes) or [f"class {i + 1}" for i in range(self.n_classes)]
            object.__setattr__(self, "class_labels", tuple(labels))
        if len(self.class_labels) != self.n_classes:
            raise ValueError(f"{self.n_classes} classes need {self.n_classes} labels, got {len(self.class_labels)}")
        if any(not label.strip() for label in self.class_labels):
            raise ValueError("class labels must not be empty")
        if any(len(label) > MAX_CLASS_LABEL for label in self.class_labels):
            raise ValueError(f"class labels must be at most {MAX_CLASS_LABEL} characters each")
        return self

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
    return [c.model_dump(mode="json") for c in conditions]
