"""Request and response bodies (pydantic): XCreate / XUpdate / XPublic per resource."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator

Role = Literal["admin", "annotator", "viewer"]
T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """One page of a list: items, the total count, and where the page starts."""

    items: list[T]
    total: int
    offset: int
    limit: int


class Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- users -------------------------------------------------------------------------------------
class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    role: Role


class UserCreated(BaseModel):
    id: int
    name: str
    role: Role
    token: str


class UserPublic(Public):
    id: int
    name: str
    role: Role
    created_at: datetime


class TokenCreated(BaseModel):
    user_id: int
    token: str


class Me(BaseModel):
    id: int | None
    name: str
    role: Role


# --- projects ----------------------------------------------------------------------------------
class ProjectCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    categories: list[str] = Field(default_factory=lambda: ["dlo"])
    description: str = ""

    @field_validator("categories")
    @classmethod
    def _categories(cls, value: list[str]) -> list[str]:
        cleaned = [c.strip() for c in value]
        if any(not c for c in cleaned):
            raise ValueError("category names must not be empty")
        if len(set(cleaned)) != len(cleaned):
            raise ValueError("category names must be unique")
        return cleaned


class ProjectUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, min_length=1, max_length=200)
    description: str | None = None
    categories: list[str] | None = None

    @field_validator("categories")
    @classmethod
    def _categories(cls, value: list[str] | None) -> list[str] | None:
        return None if value is None else ProjectCreate._categories(value)


class ProjectPublic(Public):
    id: int
    name: str
    description: str
    categories: list[str]
    owner_id: int | None
    created_at: datetime
    updated_at: datetime


class MemberCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    user_id: int
    role: Role


class MemberPublic(Public):
    project_id: int
    user_id: int
    role: Role


# --- jobs --------------------------------------------------------------------------------------
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class JobCreate(BaseModel):
    """A job request: `kind` plus that kind's own options (validated per kind)."""

    model_config = ConfigDict(extra="allow")
    kind: str


class JobPublic(Public):
    id: int
    kind: str
    project_id: int | None
    status: JobStatus
    progress: float
    message: str
    error: str | None
    result: dict[str, Any]
    params: dict[str, Any]
    attempts: int
    max_attempts: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    heartbeat_at: datetime | None


class SleepJobParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["sleep"]
    seconds: float = Field(default=1.0, ge=0, le=3600)
    steps: int = Field(default=10, ge=1, le=10000)
