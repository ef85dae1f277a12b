"""Bodies of the API-token routes (/users/me/tokens, /users/{uid}/tokens) and of signing in by
name and password (/auth/login, /users/me/password, /users/{uid}/password)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.passwords import MAX_PASSWORD_CHARS
from backend.schemas import NAME_LEN, Password, Public, Role

# the longest expiry a token can be given: ten years
MAX_EXPIRES_IN_S = 10 * 366 * 24 * 3600


class TokenCreate(BaseModel):
    """A new token: a name, an optional role cap (at most the caller's and the user's rights)
    and an optional expiry, as seconds from now or as a time (not both)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(default="default", min_length=1, max_length=NAME_LEN)
    role: Role | None = Field(
        default=None, description="cap the token's rights (default: the caller's)"
    )
    expires_in_s: int | None = Field(default=None, ge=1, le=MAX_EXPIRES_IN_S)
    expires_at: datetime | None = Field(
        default=None, description="ISO 8601; without a zone it is UTC; must be in the future"
    )

    @model_validator(mode="after")
    def _one_expiry(self) -> TokenCreate:
        if self.expires_in_s is not None and self.expires_at is not None:
            raise ValueError("give expires_in_s or expires_at, not both")
        return self


class TokenPublic(Public):
    """A token without its secret."""

    id: int
    user_id: int
    name: str
    role: Role | None = Field(description="the token's cap on its user's role (null: none)")
    created_at: datetime
    last_used_at: datetime | None = Field(description="refreshed at most once a minute")
    expires_at: datetime | None
    revoked: bool
    revoked_at: datetime | None


class TokenIssued(TokenPublic):
    """A token just made: its plain text is shown this once (only its hash is stored)."""

    token: str


# --- signing in by name and password -------------------------------------------------------
# a sign-in's token lasts 12 hours unless asked otherwise, at most 30 days (sign in again then)
DEFAULT_LOGIN_EXPIRES_S = 12 * 3600
MAX_LOGIN_EXPIRES_S = 30 * 24 * 3600


class LoginRequest(BaseModel):
    """A user's name and password, and what the token it mints is called and how long it
    lasts. Any password is checked (a wrong one is a 401 like any other); the policy applies
    to new passwords only."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=NAME_LEN)
    password: str = Field(min_length=1, max_length=MAX_PASSWORD_CHARS)
    token_name: str = Field(default="sign-in", min_length=1, max_length=NAME_LEN)
    expires_in_s: int = Field(
        default=DEFAULT_LOGIN_EXPIRES_S,
        ge=60,
        le=MAX_LOGIN_EXPIRES_S,
        description="the token's life: 60 s .. 30 days (default 12 h)",
    )


class LoginUser(BaseModel):
    """Who signed in."""

    id: int
    name: str
    role: Role


class LoginIssued(BaseModel):
    """A sign-in: an ordinary API token of the user (listed and revoked like any other), shown
    this once."""

    token: str
    token_id: int
    expires_at: datetime
    user: LoginUser


class PasswordSet(BaseModel):
    """A user's new password, set by an admin."""

    model_config = ConfigDict(extra="forbid")
    password: Password


class PasswordChange(BaseModel):
    """The caller's new password; `current_password` is required once the user has one."""

    model_config = ConfigDict(extra="forbid")
    current_password: str | None = Field(default=None, max_length=MAX_PASSWORD_CHARS)
    password: Password
