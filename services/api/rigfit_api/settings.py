"""The gateway's settings (docs/gateway.md, "Settings"): one `Settings`, read from RIGFIT_<FIELD> variables.

    Settings()                                   # RIGFIT_DATA, RIGFIT_DATABASE, ... or the defaults
    Settings(data=Path("var/data"), port=9000)   # explicit values win over the environment

Contract:
- `data` is the data directory (DATA/rigfit.db, DATA/rigs, DATA/jobs, DATA/tmp; see docs/gateway.md).
- `database` None means `sqlite:///DATA/rigfit.db`; `postgresql://...` uses PostgreSQL.
- `max_upload_mb` bounds every upload (one rig file; one job request with all its frames), in MiB.
- `max_frames` bounds the frames of one job (files, zip entries or video frames).
- `max_image_pixels` bounds width x height of one frame, checked before the full decode where the format's
  header allows it.
- `retention_days`: ended jobs older than this are deleted (files and rows); 0 keeps everything.
- `register_timeout_s` bounds one `rigfit register` subprocess (and one export subprocess).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="RIGFIT_", extra="ignore")

    data: Path = Field(Path("rigfit-data"), description="data directory (shared with the trainers)")
    database: str | None = Field(None, description="SQLAlchemy URL; None: sqlite:///DATA/rigfit.db")
    broker: str | None = Field(None, description="render broker address, e.g. tcp://127.0.0.1:5555 (health)")
    curve_dir: Path | None = Field(None, description="CURVE keys (client.key_secret, broker.key) for the broker")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    max_upload_mb: float = Field(512, gt=0, description="largest rig upload / job request, MiB")
    max_frames: int = Field(10_000, ge=1, description="most frames in one job")
    max_image_pixels: int = Field(4096 * 4096, ge=1, description="largest frame, width x height")
    lease_s: float = Field(30, gt=0, description="trainer lease on one frame, seconds")
    retention_days: float = Field(30, ge=0, description="delete ended jobs older than this; 0 keeps all")
    register_timeout_s: float = Field(600, gt=0, description="longest rig registration (and export), seconds")

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def tmp_dir(self) -> Path:
        return self.data / "tmp"

    @property
    def rigs_dir(self) -> Path:
        return self.data / "rigs"

    @property
    def jobs_dir(self) -> Path:
        return self.data / "jobs"
