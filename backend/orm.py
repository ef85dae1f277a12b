"""ORM tables: the single source of truth for everything a user made or a job produced."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, declared_attr, mapped_column, relationship


def utcnow() -> datetime:
    """Timezone-aware now, for timestamps."""
    return datetime.now(UTC)


class Base(DeclarativeBase):
    """Declarative base with a JSON type for dict/list columns."""

    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class VersionedMixin:
    """A row version for optimistic locking: every ORM update bumps it and checks that the
    row still has the version it read (StaleDataError otherwise), and clients send it back
    with If-Match so that a stale edit gets 409 instead of silently winning."""

    version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")

    @declared_attr.directive
    def __mapper_args__(cls) -> dict[str, Any]:  # noqa: N805 - SQLAlchemy's declared_attr
        return {"version_id_col": cls.__table__.c.version}  # type: ignore[attr-defined]


class TimestampMixin:
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(
        DateTime(timezone=True), default=utcnow, onupdate=utcnow
    )


class User(TimestampMixin, Base):
    __tablename__ = "users"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    role: Mapped[str] = mapped_column(String(20))
    # scrypt hash "scrypt$n$r$p$salt$hash" (hex); None: the user signs in with tokens only
    password_hash: Mapped[str | None] = mapped_column(String(300), nullable=True)
    tokens: Mapped[list[ApiToken]] = relationship(
        back_populates="user", cascade="all, delete-orphan", passive_deletes=True
    )


class ApiToken(TimestampMixin, Base):
    __tablename__ = "api_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    name: Mapped[str] = mapped_column(String(200), default="default")
    last_used_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # optional: a token past expires_at or with revoked_at set authenticates no one
    expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # a token may carry fewer rights than its user (None: the user's role)
    role: Mapped[str | None] = mapped_column(String(20), nullable=True)
    user: Mapped[User] = relationship(back_populates="tokens")


class ViewerTicket(TimestampMixin, Base):
    """A short-lived, single-use ticket that opens the 3D view signed in as `user_id`, on one
    project or planning session (the web app's links carry it, never the token itself)."""

    __tablename__ = "viewer_tickets"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    ticket_hash: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    # the rights of the token that minted it (None: the user's role)
    role: Mapped[str | None] = mapped_column(String(20), nullable=True)
    project_id: Mapped[int | None] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), nullable=True
    )
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("planning_sessions.id", ondelete="CASCADE"), nullable=True
    )
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    used_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Project(VersionedMixin, TimestampMixin, Base):
    __tablename__ = "projects"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    description: Mapped[str] = mapped_column(Text, default="")
    categories: Mapped[list[Any]] = mapped_column(JSON, default=list)
    owner_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True, index=True
    )
    # Calibration (CONTRACT: PUT /projects/{pid}/calibration replaces all three).
    T_robot_tracker: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    T_flange_camera: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    table_z: Mapped[float] = mapped_column(Float, default=0.0)
    calibration_info: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # the last trajectory planned for it: {"request": {...}, "poses": [4x4, ...]}
    trajectory: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Membership(Base):
    __tablename__ = "memberships"
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[int] = mapped_column(
        ForeignKey("users.id", ondelete="CASCADE"), primary_key=True
    )
    role: Mapped[str] = mapped_column(String(20))


class Job(TimestampMixin, Base):
    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(50), index=True)
    project_id: Mapped[int | None] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), nullable=True, index=True
    )
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    status: Mapped[str] = mapped_column(String(20), default="queued", index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str] = mapped_column(Text, default="")
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    enqueued_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    # a chunk of a fanned-out job points at the job it is part of
    parent_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), nullable=True, index=True
    )


class Camera(TimestampMixin, Base):
    __tablename__ = "cameras"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    fx: Mapped[float] = mapped_column(Float)
    fy: Mapped[float] = mapped_column(Float)
    cx: Mapped[float] = mapped_column(Float)
    cy: Mapped[float] = mapped_column(Float)
    dist: Mapped[list[Any]] = mapped_column(JSON, default=list)


class Image(TimestampMixin, Base):
    __tablename__ = "images"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    camera_id: Mapped[int | None] = mapped_column(
        ForeignKey("cameras.id", ondelete="SET NULL"), nullable=True
    )
    file_name: Mapped[str] = mapped_column(String(500))
    storage_key: Mapped[str] = mapped_column(String(200))
    media_type: Mapped[str] = mapped_column(String(50))
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    T_robot_flange: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    # None: the project's default recording
    recording_id: Mapped[int | None] = mapped_column(
        ForeignKey("recordings.id", ondelete="CASCADE"), nullable=True, index=True
    )


class Instance(VersionedMixin, TimestampMixin, Base):
    __tablename__ = "instances"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    category: Mapped[str] = mapped_column(String(200))
    diameter: Mapped[float] = mapped_column(Float)
    frame: Mapped[str] = mapped_column(String(20))
    points: Mapped[list[Any]] = mapped_column(JSON)
    # an instance labels only the posed images of its own recording (None: the default one)
    recording_id: Mapped[int | None] = mapped_column(
        ForeignKey("recordings.id", ondelete="CASCADE"), nullable=True, index=True
    )


class Annotation(VersionedMixin, TimestampMixin, Base):
    __tablename__ = "annotations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), index=True)
    category: Mapped[str] = mapped_column(String(200))
    width_px: Mapped[float] = mapped_column(Float)
    points: Mapped[list[Any]] = mapped_column(JSON)


class Mask(VersionedMixin, TimestampMixin, Base):
    """One mask of one DLO in one image: a machine prediction or a person's edit (origin)."""

    __tablename__ = "masks"
    __table_args__ = (Index("ix_masks_image_origin", "image_id", "origin"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"))
    source: Mapped[str] = mapped_column(String(20))  # "instance" | "annotation"
    instance_id: Mapped[int | None] = mapped_column(
        ForeignKey("instances.id", ondelete="CASCADE"), nullable=True, index=True
    )
    annotation_id: Mapped[int | None] = mapped_column(
        ForeignKey("annotations.id", ondelete="CASCADE"), nullable=True, index=True
    )
    category: Mapped[str] = mapped_column(String(200))
    origin: Mapped[str] = mapped_column(String(20), default="machine")  # "machine" | "human"
    rle: Mapped[dict[str, Any]] = mapped_column(JSON)
    area: Mapped[int] = mapped_column(Integer)
    bbox: Mapped[list[Any]] = mapped_column(JSON)
    score: Mapped[float | None] = mapped_column(Float, nullable=True)
    correction: Mapped[str] = mapped_column(String(20), default="none")
    model: Mapped[str | None] = mapped_column(String(200), nullable=True)
    weights_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True, index=True
    )
    info: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # a reviewer's decision: "pending" | "accepted" | "rejected" (a rejected mask stays
    # rejected through later label jobs and is left out of exports and training)
    review: Mapped[str] = mapped_column(String(20), default="pending", server_default="pending")
    reviewed_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    reviewed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Recording(VersionedMixin, TimestampMixin, Base):
    """One recorded scene of a project: its images and 3D instances, and where it differs, its
    own calibration (None fields: the project's)."""

    __tablename__ = "recordings"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    name: Mapped[str] = mapped_column(String(200))
    T_robot_tracker: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    T_flange_camera: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    table_z: Mapped[float | None] = mapped_column(Float, nullable=True)
    calibration_info: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Segmenter(TimestampMixin, Base):
    """A DLO segmentation model version trained on a project's masks: weights in storage, a
    manifest (data, options, metrics, hash) and a training curve; at most one is active."""

    __tablename__ = "segmenters"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    storage_key: Mapped[str] = mapped_column(String(200))
    sha256: Mapped[str] = mapped_column(String(64))
    manifest: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    curve: Mapped[list[Any]] = mapped_column(JSON, default=list)
    active: Mapped[bool] = mapped_column(Boolean, default=False)


class Refinement(TimestampMixin, Base):
    """What a label job's multi-view refinement found: the refined 3D centrelines and the
    refined camera poses (robot frame), for the 3D view and other clients."""

    __tablename__ = "refinements"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True
    )
    # [{"id": instance id, "centreline_robot": [[x, y, z], ...]}, ...]
    instances: Mapped[list[Any]] = mapped_column(JSON, default=list)
    # [{"image_id": int, "T_robot_camera": 4x4, "correction_mm": float, "correction_deg": float}]
    views: Mapped[list[Any]] = mapped_column(JSON, default=list)
    info: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class GroundTruthMask(TimestampMixin, Base):
    """Imported ground truth (COCO) for evaluating labels inside the product."""

    __tablename__ = "gt_masks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), index=True)
    category: Mapped[str] = mapped_column(String(200))
    rle: Mapped[dict[str, Any]] = mapped_column(JSON)
    area: Mapped[int] = mapped_column(Integer)
    external_id: Mapped[int | None] = mapped_column(BigInteger, nullable=True)  # COCO ids: 64-bit


class PlanningSession(TimestampMixin, Base):
    __tablename__ = "planning_sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    owner_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True, index=True
    )
    project_id: Mapped[int | None] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), nullable=True, index=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    length: Mapped[float] = mapped_column(Float)
    mass: Mapped[float] = mapped_column(Float)
    kd: Mapped[float] = mapped_column(Float)
    kb: Mapped[float] = mapped_column(Float)
    params_source: Mapped[str] = mapped_column(String(50), default="given")
    estimation: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    target_kind: Mapped[str] = mapped_column(String(20), default="custom")
    target: Mapped[list[Any]] = mapped_column(JSON)
    options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # "active" | "reached" (the last step's error under the session's tolerance)
    status: Mapped[str] = mapped_column(String(20), default="active", server_default="active")
    # the observations sent with the session's creation: learned from with its own steps
    prior_observations: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    # a project's segmenter that turns RGB observations into masks (None: masks, shapes, clouds)
    segmenter_id: Mapped[int | None] = mapped_column(
        ForeignKey("segmenters.id", ondelete="SET NULL"), nullable=True
    )
    steps: Mapped[list[PlanningStep]] = relationship(
        back_populates="session",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="PlanningStep.index",
    )


class PlanningStep(TimestampMixin, Base):
    __tablename__ = "planning_steps"
    __table_args__ = (UniqueConstraint("session_id", "index"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("planning_sessions.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    observed: Mapped[list[Any]] = mapped_column(JSON)
    error: Mapped[float] = mapped_column(Float)
    action: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    predicted: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    predicted_error: Mapped[float | None] = mapped_column(Float, nullable=True)
    info: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # the estimate the step planned with: {"kd", "kb", "ratio", "ratio_uncertainty", ...}
    estimate: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # the action that ran between the previous step's shape and this one's (None: none ran)
    executed_action: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    hold_reason: Mapped[str | None] = mapped_column(String(300), nullable=True)
    # what the session saw in a mask, photo or cloud observation (None: a shape was sent):
    # {"kind", "size", "mask" (COCO RLE), "dense_px", "length", "width_px", "table_z", ...}
    observation: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    session: Mapped[PlanningSession] = relationship(back_populates="steps")


class Dataset(TimestampMixin, Base):
    """A simulated DLO dataset (shards in the data dir)."""

    __tablename__ = "datasets"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    owner_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    n_samples: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(BigInteger)  # seeds are 0 .. 2^63-1
    shard_size: Mapped[int] = mapped_column(Integer)
    path: Mapped[str] = mapped_column(String(500))
    status: Mapped[str] = mapped_column(String(20), default="queued")
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True
    )
    manifest: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
