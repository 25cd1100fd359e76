"""A service function's refusal changes nothing, whatever it had done before it refused."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Invalid, nothing_on_refusal
from app.models import Experiment


@nothing_on_refusal
def add_then_refuse(session: Session, *, name: str) -> None:
    session.add(Experiment(name=name, env_id="HalfCheetah-v5"))
    session.flush()  # written to the transaction, as a service may before it finds a problem
    raise Invalid("refused after writing")


def test_a_refusal_rolls_back_what_the_service_had_written(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        with pytest.raises(Invalid, match="refused after writing"):
            add_then_refuse(session, name="half-made")
        # The same session, as the route that shows the error page uses it: nothing is there.
        assert session.scalar(select(func.count(Experiment.id))) == 0
        session.commit()
    with session_factory() as session:
        assert session.scalar(select(func.count(Experiment.id))) == 0
