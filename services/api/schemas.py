"""Request and response bodies of the API (separate from the ORM models)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class EpisodeCreate(BaseModel):
    """``POST /v1/episodes``: open an upload."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field("", max_length=300)
    metadata: dict[str, Any] = Field(default_factory=dict, description="free-form, kept with the episode")
    idempotency_key: str | None = Field(None, max_length=200,
                                        description="a retried init with the same key returns the same episode")
    sha256: str | None = Field(None, description="the whole file's SHA-256 (hex), verified at commit")
    size_bytes: int | None = Field(None, gt=0, description="the whole file's size, verified at commit")
    params: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="stage name -> parameter overrides, nested like the stage's "
        "parameters (e.g. {\"qc\": {\"gates\": {\"max_scale_error\": 0.03}}}); {\"preset\": NAME} picks a "
        "named preset; checked at init and at commit (422 naming the field)")
    webhook_url: str | None = Field(None, max_length=2000, description="POSTed once the episode finishes")
    webhook_secret: str | None = Field(None, max_length=200, description="HMAC-SHA256 key signing the webhook")


class CommitBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    size_bytes: int | None = Field(None, gt=0)
    sha256: str | None = None
    parts: int | None = Field(None, gt=0, description="number of parts (default: the highest received)")


class RestartBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    params: dict[str, dict[str, Any]] = Field(default_factory=dict,
                                              description="new parameters for stages that are re-run")


class OverrideBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    verdict: Literal["pass", "fail"]
    reason: str = Field(..., min_length=3, max_length=5000)


class StageOut(BaseModel):
    name: str
    status: str
    progress: float = Field(description="0-100")
    message: str
    attempt: int
    input_hash: str | None
    artifact_key: str | None
    reused: bool
    queued_at: str | None
    started_at: str | None
    finished_at: str | None
    wall_time_s: float | None
    peak_rss_bytes: int | None
    heartbeat_at: str | None
    error: dict[str, Any] | None
    summary: dict[str, Any] | None


class EpisodeOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: str
    project: str
    name: str
    state: Literal["uploading", "queued", "running", "failed", "qc_failed", "published", "canceled"]
    duplicate_of: str | None
    sha256: str | None
    size_bytes: int | None
    created_at: str | None
    committed_at: str | None
    started_at: str | None
    finished_at: str | None
    published_at: str | None
    publish_count: int
    last_error: dict[str, Any] | None = Field(description="{stage, kind, message, topic?, field?, rule?}")
    plan: list[str]
    inputs: dict[str, Any] = Field(default_factory=dict, description="user inputs: name -> {sha256, size_bytes}")
    stages: list[StageOut] | None = None
    progress: float | None = None
    timings: dict[str, Any] | None = None
    qc: dict[str, Any] | None = None


class EpisodeList(BaseModel):
    items: list[EpisodeOut]
    total: int


class InputOut(BaseModel):
    name: str
    key: str
    sha256: str
    size_bytes: int


class PartOut(BaseModel):
    n: int
    size_bytes: int
    sha256: str


class CommitOut(EpisodeOut):
    deduplicated: bool = False
