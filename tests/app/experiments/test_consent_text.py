"""The consent page takes the researcher's own text (ethics approval, pay, duration, contact),
set in the experiment form, beside the summary the app writes, whose grammar fits any length."""

from __future__ import annotations

import random

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from app.experiments import balancing, service
from app.models import Experiment, Participant
from app.participants.study import consent_summary, duration_words
from tests.app.conftest import page_csrf
from tests.app.experiments.test_forms import create, edit, experiment_form, get

CONSENT = (
    "Approved by the **University Ethics Board** (ref. ERC-2024-117).\n\n"
    "- Pay: £4.50 for about 35 minutes\n- Contact: [study@example.org](mailto:study@example.org)\n\n"
    "<script>alert(1)</script>"
)


def _participant_token(session_factory: sessionmaker[Session], experiment_id: int) -> str:
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        balancing.add_participants(session, experiment=experiment, n=1, rng=random.Random(0))
        return session.query(Participant).filter_by(experiment_id=experiment_id).one().token


def test_the_consent_text_is_set_in_the_form_and_shown_on_the_consent_page_as_markdown(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = create(researcher_client, consent_text=CONSENT)
    assert get(session_factory, experiment_id).consent_text == CONSENT
    form = researcher_client.get(f"/experiments/{experiment_id}/edit").text
    assert 'id="consent_text"' in form and "ERC-2024-117" in form
    overview = researcher_client.get(f"/experiments/{experiment_id}").text
    assert "<strong>University Ethics Board</strong>" in overview and "<script>alert" not in overview

    page = researcher_client.get(f"/p/{_participant_token(session_factory, experiment_id)}").text
    assert '<p class="lead" id="consent-summary">You will teach a simulated robot' in page
    consent = page[page.index('id="consent-text"'):page.index('id="consent-form"')]
    assert "<strong>University Ethics Board</strong>" in consent
    assert "<li>Pay: £4.50 for about 35 minutes</li>" in consent
    assert '<a href="mailto:study@example.org">study@example.org</a>' in consent
    assert "<script>" not in consent and "&lt;script&gt;alert(1)&lt;/script&gt;" in consent  # escaped, as instructions


def test_the_consent_text_is_changed_in_the_edit_form_copied_by_a_clone_and_may_be_empty(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = create(researcher_client)
    assert get(session_factory, experiment_id).consent_text == ""
    page = researcher_client.get(f"/p/{_participant_token(session_factory, experiment_id)}").text
    assert 'id="consent-summary"' in page and 'id="consent-text"' not in page  # the summary alone
    assert edit(researcher_client, experiment_id, consent_text="Pay: **£3**.").status_code == 303
    assert get(session_factory, experiment_id).consent_text == "Pay: **£3**."
    with session_factory() as session:
        source = session.get(Experiment, experiment_id)
        assert source is not None
        assert service.clone_experiment(session, experiment=source).consent_text == "Pay: **£3**."
    csrf = page_csrf(researcher_client, "/experiments/new")
    too_long = researcher_client.post(
        "/experiments/new", data={"csrf_token": csrf, **experiment_form(consent_text="x" * 20_001)}
    )
    assert too_long.status_code == 422 and "Consent text" in too_long.text


@pytest.mark.parametrize(
    ("minutes", "words"),
    [(1, "1 minute"), (2, "2 minutes"), (30, "30 minutes"), (1.5, "1.5 minutes"), (0.5, "30 seconds"),
     (1 / 60, "1 second")],
)  # fmt: skip
def test_lengths_read_as_words(minutes: float, words: str) -> None:
    assert duration_words(minutes) == words


def test_the_generated_summary_says_1_minute_and_2_minutes_each() -> None:
    def summary(**fields: object) -> str:
        base = {"conditions": [{"kind": "preference"}], "condition_minutes": 1, "break_minutes": 0,
                "questionnaire_after_condition": None}  # fmt: skip
        return consent_summary(Experiment(**{**base, **fields}))

    assert summary().startswith("You will teach a simulated robot by labelling short clips of its behaviour, for 1 minute.")
    two = summary(conditions=[{"kind": "preference"}, {"kind": "rating", "n_classes": 2}], condition_minutes=2,
                  break_minutes=5, questionnaire_after_condition="nasa-tlx")  # fmt: skip
    assert two.startswith(
        "You will teach a simulated robot by labelling short clips of its behaviour, in two ways, for 2 minutes each, "
        "with a short questionnaire after each and a break in between."
    )
    assert "1 minutes" not in summary() and "minutes each" not in summary()
