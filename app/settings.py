"""The one typed settings object, read from the environment when asked for."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.models import CheckpointStore


class Settings(BaseSettings):
    """Process-wide configuration. Environment variables override each field by name."""

    model_config = SettingsConfigDict(env_prefix="", extra="ignore")

    database_url: str = Field(
        default="sqlite:///./data/rbrl.db",
        description="SQLAlchemy URL. SQLite by default; postgresql+psycopg://... for scale-out.",
    )
    data_dir: Path = Field(
        default=Path("./data"),
        description="This process's files: the checkpoint cache (or the checkpoints, with CHECKPOINT_STORE=directory).",
    )
    # --- checkpoints (trainer.checkpoints; docs/scaling.md) ---
    checkpoint_store: CheckpointStore = Field(
        default=CheckpointStore.database,
        description=(
            "Where the trainer keeps checkpoints: `database` (any worker on any host can resume a run; "
            "the default, SQLite too) or `directory` (under the saving worker's DATA_DIR: one host only)."
        ),
    )
    checkpoint_keep: int = Field(
        default=3, ge=1, description="Checkpoint versions per run that keep their bytes; older ones keep only steps and labels."
    )
    host: str = Field(default="127.0.0.1", description="Address the web app binds to.")
    port: int = Field(default=8000, description="Port the web app listens on.")
    public_url: str | None = Field(
        default=None, description="Base URL printed for people; defaults to http://host:port."
    )
    sqlite_busy_timeout_ms: int = Field(
        default=5000,
        description="How long a web request waits on a database lock: SQLite busy timeout, PostgreSQL lock_timeout.",
    )
    researcher_password: SecretStr | None = Field(
        default=None,
        description="The password of the account `researcher`; without it one is generated and printed once.",
    )
    # --- sessions and login (app.accounts.auth, app.accounts.service, app.accounts.login_limit) ---
    session_idle_minutes: float = Field(
        default=120.0, gt=0, description="A researcher session ends after this long without a request."
    )
    session_max_hours: float = Field(
        default=24.0, gt=0, description="A researcher session ends this long after login, however busy."
    )
    cookie_secure: bool | None = Field(
        default=None,
        description="Mark cookies Secure (HTTPS only). Unset: when the request came over HTTPS or PUBLIC_URL is https.",
    )
    trusted_proxies: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description=(
            "Addresses or networks (comma-separated) of reverse proxies whose X-Forwarded-For and "
            "X-Forwarded-Proto are believed; empty: none, the peer's address is the client's."
        ),
    )
    login_max_failures: int = Field(
        default=5, ge=1, description="Failed logins to one account from one address per window before a back-off."
    )
    login_address_max_failures: int = Field(
        default=20, ge=1, description="Failed logins from one address (any accounts) per window before a back-off."
    )
    login_account_max_failures: int = Field(
        default=50,
        ge=1,
        description=(
            "Failed logins to one account (any addresses) per window before a back-off, which spares "
            "addresses that logged in to that account before."
        ),
    )
    login_window_s: float = Field(default=60.0, gt=0, description="The window the login limits count over.")
    login_max_block_s: float = Field(
        default=3600.0, gt=0, description="The longest back-off; each block in a row doubles, from one window."
    )
    api_docs: bool = Field(
        default=False, description="Serve interactive API docs at /docs (local assets); /openapi.json is always served."
    )

    @field_validator("trusted_proxies", mode="before")
    @classmethod
    def _split_proxies(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("trusted_proxies")
    @classmethod
    def _check_proxies(cls, value: list[str]) -> list[str]:
        for item in value:
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"TRUSTED_PROXIES: {item!r} is not an IP address or network") from None
        return value

    @property
    def base_url(self) -> str:
        return self.public_url or f"http://{self.host}:{self.port}"


def get_settings() -> Settings:
    """Read settings now (never at import time), so tests and processes can set the environment first."""
    return Settings()
