"""/docs: off unless API_DOCS; then a page the app's own CSP allows (local script, nothing
inline, nothing from another origin). /openapi.json is always there."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

pytestmark = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)


def test_stock_docs_are_off_and_the_openapi_document_stays(client: TestClient) -> None:
    assert client.get("/docs").status_code == 404
    assert client.get("/redoc").status_code == 404
    spec = client.get("/openapi.json")
    assert spec.status_code == 200 and "/api/participant/{token}/next" in spec.json()["paths"]


def test_api_docs_page_uses_local_assets_only(settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"api_docs": True}))
    try:
        with TestClient(app) as client:
            page = client.get("/docs")
            assert page.status_code == 200
            assert "script-src 'self'" in page.headers["content-security-policy"]
            scripts = re.findall(r"<script([^>]*)>(.*?)</script>", page.text, re.S)
            assert scripts and all(body.strip() == "" for _, body in scripts)  # no inline script
            sources = [s for s in re.findall(r'(?:src|href)="([^"]+)"', page.text) if not s.startswith("#")]
            assert all(source.startswith("/") for source in sources), sources  # nothing from a CDN
            for source in sources:
                assert client.get(source).status_code == 200, source
            assert client.get("/redoc").status_code == 404
    finally:
        app.state.engine.dispose()
