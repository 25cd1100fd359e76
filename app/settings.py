"""The one typed settings object, read from the environment when asked for."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Process-wide configuration. Environment variables override each field by name."""

    model_config = SettingsConfigDict(env_prefix="", extra="ignore")

    database_url: str = Field(
        default="sqlite:///./data/rbrl.db",
        description="SQLAlchemy URL. SQLite by default; postgresql+psycopg://... for scale-out.",
    )
    data_dir: Path = Field(default=Path("./data"), description="Checkpoints and other files live here.")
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
        default=None, description="The researcher login's password; without it one is generated and printed once."
    )

    @property
    def base_url(self) -> str:
        return self.public_url or f"http://{self.host}:{self.port}"


def get_settings() -> Settings:
    """Read settings now (never at import time), so tests and processes can set the environment first."""
    return Settings()
