"""Class anchors: example clips per rating class, set on the experiment page (from a stored clip or
an upload), shown in the sample-videos stage and in the rating page's overlay, served under the
participant's token; wrong ones refused with nothing stored; a clone copies them."""

from __future__ import annotations

from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import PreferenceCondition, RatingCondition
from app.errors import Conflict, Invalid
from app.experiments.service import clone_experiment
from app.models import AttentionCheck, ClassAnchor, Clip, Experiment, Participant, Query, utcnow
from app.raters import anchors, attention
from tests.app.conftest import page_csrf
from tests.app.experiments.test_uploads import mp4_header_then_html
from tests.conftest import CLASSES, Study, make_study
from trainer.rl.render import EncodedClip
from trainer.rl.segments import SegmentData


def first_clip(session: Session, study: Study) -> Clip:
    query = session.get(Query, study.query_ids[0])
    assert query is not None
    return query.clip_a


def experiment_of(session: Session, study: Study) -> Experiment:
    experiment = session.get(Experiment, study.experiment_id)
    assert experiment is not None
    return experiment


def rating_study(session_factory: sessionmaker[Session], segment: SegmentData, clip: EncodedClip) -> Study:
    return make_study(
        session_factory, condition=RatingCondition(n_classes=4, class_labels=tuple(CLASSES)), segment=segment,
        clip=clip, n_queries=2,
    )  # fmt: skip


def add_two(session_factory: sessionmaker[Session], study: Study) -> tuple[int, int]:
    """An anchor of "very bad" from a stored clip, and an uploaded one of "very good"."""
    with session_factory() as session:
        experiment = experiment_of(session, study)
        clip = first_clip(session, study)
        worst = anchors.add_anchor_from_clip(
            session, experiment=experiment, condition="rating-4", class_index=0, clip_id=clip.id,
            caption="falls over", now=utcnow(),
        )  # fmt: skip
        best = anchors.add_anchor(
            session, experiment=experiment, condition="rating-4", class_index=3, video=clip.video, caption="",
            now=utcnow(),
        )  # fmt: skip
        return worst.id, best.id


def test_anchors_are_shown_with_the_sample_videos_and_served_to_the_experiments_participants(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    other = rating_study(session_factory, real_segment, real_clip)
    worst, best = add_two(session_factory, study)
    with session_factory() as session:
        experiment = experiment_of(session, study)
        experiment.flow = "study"  # consent, then the sample videos
        participant = session.scalars(select(Participant).where(Participant.token == study.token)).one()
        participant.stage_index = 1
        session.commit()
    page = client.get(f"/p/{study.token}")
    assert page.status_code == 200
    text = page.text
    assert "What each rating means" in text
    assert text.index("This is <em>very bad</em>") < text.index("This is <em>very good</em>")
    assert "This is <em>bad</em>" not in text  # a class without anchors shows none
    assert f"/api/participant/{study.token}/anchors/{worst}.mp4" in text and "falls over" in text
    video = client.get(f"/api/participant/{study.token}/anchors/{worst}.mp4")
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    assert video.content == real_clip.video
    ranged = client.get(f"/api/participant/{study.token}/anchors/{best}.mp4", headers={"Range": "bytes=0-9"})
    assert ranged.status_code == 206 and ranged.content == real_clip.video[:10]
    # Another experiment's participant, and an unknown token, get nothing.
    assert client.get(f"/api/participant/{other.token}/anchors/{worst}.mp4").status_code == 404
    assert client.get(f"/api/participant/nobody/anchors/{worst}.mp4").status_code == 404


def test_the_rating_page_has_the_overlay_only_with_anchors(
    client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    assert 'id="anchors-dialog"' not in client.get(f"/p/{study.token}").text
    worst, _ = add_two(session_factory, study)
    page = client.get(f"/p/{study.token}").text
    assert 'id="anchors-dialog"' in page and 'id="anchors-open"' in page and "/static/anchors.css" in page
    assert f"/api/participant/{study.token}/anchors/{worst}.mp4" in page
    assert 'preload="none"' in page  # loaded when opened, not with every clip


def test_wrong_anchors_are_refused_and_nothing_is_stored(
    session_factory: sessionmaker[Session], real_segment: SegmentData, real_clip: EncodedClip
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    pref = make_study(session_factory, condition=PreferenceCondition(), segment=real_segment, clip=real_clip, n_queries=1)
    with session_factory() as session:
        experiment = experiment_of(session, study)
        clip = first_clip(session, study)
        now = utcnow()
        with pytest.raises(Invalid, match="4 classes"):
            anchors.add_anchor_from_clip(
                session, experiment=experiment, condition="rating-4", class_index=4, clip_id=clip.id, caption="", now=now
            )
        with pytest.raises(Invalid, match="not an MP4"):
            anchors.add_anchor(
                session, experiment=experiment, condition="rating-4", class_index=0, video=b"GIF89a" * 10, caption="",
                now=now,
            )
        with pytest.raises(Invalid, match="not an MP4"):  # a real MP4 header, then a web page
            anchors.add_anchor(
                session, experiment=experiment, condition="rating-4", class_index=0,
                video=mp4_header_then_html(clip.video), caption="", now=now,
            )  # fmt: skip
        with pytest.raises(Invalid, match="rating condition"):
            anchors.add_anchor(
                session, experiment=experiment_of(session, pref), condition="preference", class_index=0,
                video=clip.video, caption="", now=now,
            )
        for _ in range(anchors.MAX_PER_CLASS):
            anchors.add_anchor(
                session, experiment=experiment, condition="rating-4", class_index=1, video=clip.video, caption="",
                now=now,
            )
        with pytest.raises(Invalid, match="at most"):
            anchors.add_anchor(
                session, experiment=experiment, condition="rating-4", class_index=1, video=clip.video, caption="",
                now=now,
            )
        experiment.started_at = now - timedelta(minutes=1)
        session.commit()
        with pytest.raises(Conflict, match="started"):
            anchors.add_anchor(
                session, experiment=experiment, condition="rating-4", class_index=2, video=clip.video, caption="",
                now=now,
            )
        assert session.scalar(select(func.count(ClassAnchor.id))) == anchors.MAX_PER_CLASS


def test_the_experiment_page_adds_lists_and_removes_anchors_and_checks_and_a_clone_copies_them(
    researcher_client: TestClient, session_factory: sessionmaker[Session], real_segment: SegmentData,
    real_clip: EncodedClip,
) -> None:
    study = rating_study(session_factory, real_segment, real_clip)
    with session_factory() as session:
        clip_id = first_clip(session, study).id
    path = f"/experiments/{study.experiment_id}"
    token = page_csrf(researcher_client, path)
    added = researcher_client.post(
        f"{path}/anchors/from-clip", data={"csrf_token": token, "clip_id": str(clip_id), "anchor_class": "rating-4:2"},
        follow_redirects=False,
    )
    assert added.status_code == 303 and added.headers["location"].endswith("notice=anchor-added#anchors")
    checked = researcher_client.post(
        f"{path}/checks", data={"csrf_token": token, "clip_id": str(clip_id), "anchor_class": "rating-4:0"},
        follow_redirects=False,
    )
    assert checked.status_code == 303
    refused = researcher_client.post(
        f"{path}/anchors/from-clip", data={"csrf_token": token, "clip_id": "x", "anchor_class": "rating-4:2"}
    )
    assert refused.status_code == 422 and "the clip id is a whole number" in refused.text
    page = researcher_client.get(path).text
    assert "Class anchors" in page and f"(clip {clip_id})" in page
    assert f"clip {clip_id} must be rated “very bad”" in page
    with session_factory() as session:
        anchor = session.scalars(select(ClassAnchor)).one()
        assert (anchor.condition, anchor.class_index, anchor.clip_id) == ("rating-4", 2, clip_id)
        check = session.scalars(select(AttentionCheck)).one()
        assert (check.condition, check.expected_class) == ("rating-4", 0)
        copy = clone_experiment(session, experiment=experiment_of(session, study))
        copied = anchors.list_anchors(session, experiment_id=copy.id)
        assert [(a.condition, a.class_index, a.clip_id) for a in copied] == [("rating-4", 2, clip_id)]
        assert [(c.condition, c.clip_id, c.expected_class) for c in attention.list_checks(session, experiment_id=copy.id)] == [
            ("rating-4", clip_id, 0)
        ]
        anchor_id, check_id = anchor.id, check.id
    video = researcher_client.get(f"{path}/anchors/{anchor_id}.mp4")
    assert video.status_code == 200 and video.content == real_clip.video
    assert researcher_client.post(f"{path}/anchors/{anchor_id}/delete", data={"csrf_token": token}, follow_redirects=False).status_code == 303
    assert researcher_client.post(f"{path}/checks/{check_id}/delete", data={"csrf_token": token}, follow_redirects=False).status_code == 303
    with session_factory() as session:
        assert anchors.list_anchors(session, experiment_id=study.experiment_id) == []
        assert attention.list_checks(session, experiment_id=study.experiment_id) == []
