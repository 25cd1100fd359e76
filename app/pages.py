"""What every HTML route uses: rendering a template, the redirect after a POST, the parsed form."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from starlette.datastructures import FormData


def render(
    request: Request, name: str, context: dict[str, Any], status_code: int = 200, headers: dict[str, str] | None = None
) -> HTMLResponse:
    return request.app.state.templates.TemplateResponse(  # type: ignore[no-any-return]
        request, name, context, status_code=status_code, headers=headers
    )


def redirect(url: str, headers: dict[str, str] | None = None) -> RedirectResponse:
    """303: the browser follows a POST's answer with a GET."""
    return RedirectResponse(url, status_code=303, headers=headers)


async def form_data(request: Request) -> FormData:
    """The submitted form (parsed once; the CSRF check reads the same one)."""
    return await request.form()


FormDep = Annotated[FormData, Depends(form_data)]


def form_texts(form: FormData) -> dict[str, str]:
    """The form's text fields (uploads left out)."""
    return {key: value for key, value in form.items() if isinstance(value, str)}
