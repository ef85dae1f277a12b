"""Bodies of the API-token routes (/users/me/tokens, /users/{uid}/tokens)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.schemas import NAME_LEN, Public, Role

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
