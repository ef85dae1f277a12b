"""Request and response bodies (pydantic): XCreate / XUpdate / XPublic per resource."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from fastapi import Path, Query
from pydantic import BaseModel, ConfigDict, Field, JsonValue, field_validator

from backend.passwords import MAX_PASSWORD_CHARS, MIN_PASSWORD_CHARS

Role = Literal["admin", "annotator", "viewer"]
T = TypeVar("T")

# --- bounds every route shares (docs/LIMITS.md) ------------------------------------------------
# Ids are what a database's signed 64-bit integer holds: 1 .. 2^63-1 (others: 422, never a 5xx).
MAX_ID = 2**63 - 1
# Seeds (passed on to numpy / torch, or stored in a BigInteger column): 0 .. 2^63-1.
MAX_SEED = 2**63 - 1
NAME_LEN = 200  # String(200) columns: names, categories
TEXT_LEN = 10_000  # Text columns (descriptions): a cap, not the column's
MAX_CATEGORIES = 100

IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description="an id: 1 .. 2^63-1")]
IdQuery = Annotated[int, Query(ge=1, le=MAX_ID, description="an id: 1 .. 2^63-1")]
Id = Annotated[int, Field(ge=1, le=MAX_ID, description="an id: 1 .. 2^63-1")]
Seed = Annotated[int, Field(ge=0, le=MAX_SEED, description="0 .. 2^63-1")]
Name = Annotated[str, Field(max_length=NAME_LEN)]
Category = Annotated[str, Field(min_length=1, max_length=NAME_LEN)]


def _refuse_null(cls: Any, value: Any) -> Any:
    if value is None:
        raise ValueError("may not be null (leave the field out to keep its value)")
    return value


def not_null(*fields: str) -> Any:
    """A validator for an update body's fields that may be left out but not sent as null
    (null would set a column that cannot hold it): 422 naming the field. With NOT_NULL (the
    same names) the schema says so too (`no_null_branches`)."""
    return field_validator(*fields, mode="before")(_refuse_null)


def no_null_branches(schema: dict[str, Any], model: Any) -> None:
    """json_schema_extra of update bodies: the fields in `model.NOT_NULL` show their type
    without its null branch and without `"default": null` (they may be left out, not null)."""
    for name in getattr(model, "NOT_NULL", ()):
        prop = schema.get("properties", {}).get(name)
        if not prop or "anyOf" not in prop:
            continue
        branches = [b for b in prop["anyOf"] if b != {"type": "null"}]
        if len(branches) == 1:
            del prop["anyOf"]
            prop.pop("default", None)
            prop.update(branches[0])


class Page(BaseModel, Generic[T]):
    """One page of a list: items, the total count, and where the page starts."""

    items: list[T]
    total: int
    offset: int
    limit: int


class Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- users -------------------------------------------------------------------------------------
# A new password: the policy of backend.passwords (8 .. 1024 characters; 422 naming the field)
Password = Annotated[
    str,
    Field(
        min_length=MIN_PASSWORD_CHARS,
        max_length=MAX_PASSWORD_CHARS,
        description=f"{MIN_PASSWORD_CHARS} .. {MAX_PASSWORD_CHARS} characters; stored as "
        "its scrypt hash, never shown",
    ),
]


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=NAME_LEN)
    role: Role
    password: Password | None = Field(
        default=None, description="optional: lets the user sign in by name (POST /auth/login)"
    )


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
    has_password: bool = Field(description="whether the user can sign in by name and password")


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
    name: str = Field(min_length=1, max_length=NAME_LEN)
    categories: list[Category] = Field(default_factory=lambda: ["dlo"], max_length=MAX_CATEGORIES)
    description: str = Field(default="", max_length=TEXT_LEN)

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
    """The fields given change (null, as leaving a field out, changes nothing)."""

    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, min_length=1, max_length=NAME_LEN)
    description: str | None = Field(default=None, max_length=TEXT_LEN)
    categories: list[Category] | None = Field(default=None, max_length=MAX_CATEGORIES)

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
    user_id: Id
    role: Role


class MemberPublic(Public):
    project_id: int
    user_id: int
    role: Role


# --- jobs --------------------------------------------------------------------------------------
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


# The kinds a client may submit (backend.jobs.kinds.PROJECT_JOB_KINDS; a test keeps the two
# equal): in the schema so that a generated client offers them; test-only kinds are not here.
PUBLIC_JOB_KINDS: list[JsonValue] = ["evaluate", "label", "train-segmenter"]


class JobCreate(BaseModel):
    """A job request: `kind` plus that kind's own options (validated per kind)."""

    model_config = ConfigDict(
        extra="allow", json_schema_extra={"examples": [{"kind": "label", "correction": "cnn"}]}
    )
    kind: str = Field(max_length=50, json_schema_extra={"enum": PUBLIC_JOB_KINDS})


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
