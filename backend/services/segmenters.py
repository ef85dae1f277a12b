"""Segmenters: DLO instance segmentation models trained on a project's masks by the
`train-segmenter` job. What trains them (`training_masks`), their versions (list, detail, the
project's active one), their download (TorchScript + manifest, for a robot cell without
dlolab), and their use: one process-wide predictor per model version for pre-labelling images
(`backend.jobs.prelabel`) and for planning sessions that observe RGB photos
(`segment_photo`). docs/SEGMENTER.md "In the service".
"""

from __future__ import annotations

import io
import json
import tempfile
import threading
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from backend.auth import Principal, get_project_for, project_role
from backend.errors import NotFound, field_error
from backend.orm import Image, Mask, Project, Segmenter
from backend.services.common import paginate
from backend.settings import Settings
from backend.storage import read_bytes, store_bytes

SOURCE = "segmenter"  # Mask.source of a segmenter's masks (beside "instance" and "annotation")
PREDICTORS_KEPT = 4  # model versions a process keeps loaded (LRU)
EXPORT_README = """dlolab segmenter {id} ({name}) of project {project_id}

segmenter.pt    TorchScript (torch.jit.load): x (1, 3, H, W) float32 RGB in [0, 1], any size
                -> (prob (1, 1, H, W) DLO probability, embedding (1, E, H, W))
postprocess.py  numpy only: group_instances(prob, embedding, threshold, bandwidth) -> the DLO
                instance masks; segment(model, rgb) runs both as dlolab does
manifest.json   how it was trained: data, options, metrics, sha256 of the dlolab weights file;
                "threshold" and "bandwidth" are the values dlolab uses

    import json, numpy as np, torch, postprocess
    model = torch.jit.load("segmenter.pt").eval()
    manifest = json.load(open("manifest.json"))
    masks = postprocess.segment(model, rgb, manifest)  # rgb: (H, W, 3) uint8
"""
POSTPROCESS_HEAD = '''"""The dlolab segmenter's outputs -> DLO instance masks (numpy only; from
models/segmenter.py of dlolab)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_THRESHOLD = {threshold!r}
DEFAULT_BANDWIDTH = {bandwidth!r}


'''
POSTPROCESS_SEGMENT = '''

def segment(model, rgb, manifest=None):
    """Run the TorchScript model on an (H, W, 3) uint8 RGB image -> its instances, largest
    first, with the manifest's threshold and bandwidth (as dlolab's predictor)."""
    import torch

    manifest = manifest or {{}}
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    with torch.inference_mode():
        prob, emb = model(x)
    return group_instances(
        prob[0, 0].float().numpy(),
        emb[0].float().numpy(),
        threshold=float(manifest.get("threshold", DEFAULT_THRESHOLD)),
        bandwidth=float(manifest.get("bandwidth", DEFAULT_BANDWIDTH)),
    )
'''


def segmenters_dir(settings: Settings) -> Path:
    """Where model files live: content-addressed (backend.storage) under the data dir."""
    return settings.data_dir / "segmenters"


# --- what trains a model -----------------------------------------------------------------------
def dlo_key(m: Mask) -> tuple[int, str, int]:
    """The DLO of an image a mask is of: (image, source, instance or annotation id); each of a
    segmenter's masks is a DLO of its own (its mask id)."""
    if m.source == "instance" and m.instance_id is not None:
        return (m.image_id, m.source, m.instance_id)
    if m.source == "annotation" and m.annotation_id is not None:
        return (m.image_id, m.source, m.annotation_id)
    return (m.image_id, m.source, m.id)


def usable_for_training(m: Mask, min_score: float) -> bool:
    """A person's mask or an accepted one always; a pending machine mask only with a score of
    at least `min_score`; a rejected mask never."""
    if m.review == "rejected":
        return False
    if m.origin == "human" or m.review == "accepted":
        return True
    return m.score is not None and m.score >= min_score


def _rank(m: Mask) -> tuple[bool, bool, int]:
    """Which of two usable masks of one DLO trains: a person's, then an accepted one, then the
    newer."""
    return (m.origin == "human", m.review == "accepted", m.id)


@dataclass
class TrainingData:
    """The masks a model trains on, by image id (each image's DLOs one mask each), and the
    images left out with the reason; `counts` says what was looked at."""

    masks: dict[int, list[Mask]] = field(default_factory=dict)
    left_out: dict[int, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def mask_ids(self) -> list[int]:
        return sorted(m.id for ms in self.masks.values() for m in ms)


def training_masks(
    session: Session, project_id: int, min_score: float, image_ids: list[int] | None = None
) -> TrainingData:
    """The project's current masks a segmenter trains on (`usable_for_training`), one per DLO
    and image (`_rank` picks). An image with a labelled DLO (a 3D instance or a 2D annotation)
    whose every mask is unusable (rejected, or a machine's below `min_score`) is left out
    whole: the DLO is in its pixels, and training on it without the DLO's mask would teach
    the network that the DLO is table. A segmenter's own unusable masks (a false detection,
    often) only drop themselves."""
    stmt = select(Mask).where(Mask.project_id == project_id).order_by(Mask.image_id, Mask.id)
    if image_ids:
        stmt = stmt.where(Mask.image_id.in_(image_ids))
    chosen: dict[tuple[int, str, int], Mask] = {}
    unlabelled: dict[tuple[int, str, int], str] = {}
    counts = {"masks": 0, "rejected": 0, "below_score": 0}
    for m in session.execute(stmt).scalars():
        counts["masks"] += 1
        key = dlo_key(m)
        if not usable_for_training(m, min_score):
            reason = "rejected" if m.review == "rejected" else "below_score"
            counts[reason] += 1
            if m.source != SOURCE:
                unlabelled.setdefault(key, reason)
            continue
        have = chosen.get(key)
        if have is None or _rank(m) > _rank(have):
            chosen[key] = m
    data = TrainingData(counts=counts)
    for key, reason in unlabelled.items():
        if key not in chosen:
            data.left_out.setdefault(key[0], f"a {key[1]} {key[2]} has only {reason} masks")
    for key, m in sorted(chosen.items()):
        if key[0] not in data.left_out:
            data.masks.setdefault(key[0], []).append(m)
    counts["images"] = len(data.masks)
    counts["training_masks"] = sum(len(v) for v in data.masks.values())
    counts["images_left_out"] = len(data.left_out)
    return data


def finite_json(value: Any) -> Any:
    """`value` as plain JSON: every NaN or infinity made None (JSON columns on PostgreSQL and
    the API's answers take no NaN; a trainer without validation images reports NaN losses),
    numpy scalars and str subclasses (torch's version) made Python's (the manifest is also
    pickled into the weights file, which loads with torch's weights_only)."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, str):
        return str(value)
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value


def no_training_data(data: TrainingData, min_score: float) -> str | None:
    """Why `data` trains nothing (None: it has masks): what the project's masks were."""
    if data.masks:
        return None
    c = data.counts
    if not c.get("masks"):
        return "the project has no masks yet: run a label job or draw masks first"
    parts = [f"{c['masks']} masks"]
    if c.get("rejected"):
        parts.append(f"{c['rejected']} rejected")
    if c.get("below_score"):
        parts.append(f"{c['below_score']} machine masks scored below min_score {min_score:g}")
    if data.left_out:
        parts.append(f"{len(data.left_out)} images left out for a DLO without a usable mask")
    return "no usable masks to train on (" + ", ".join(parts) + ")"


def check_segmenter_job(
    session: Session, project_id: int | None, params: dict[str, Any]
) -> dict[str, Any]:
    """At submit: a `train-segmenter` job needs usable masks (422 naming why), a `label` job
    with `segmenter` one of the project's models ("active": the project's active one, stored
    as its id); returns the params to store."""
    if project_id is None:
        return params
    if params.get("kind") == "train-segmenter":
        data = training_masks(session, project_id, params["min_score"], params.get("image_ids"))
        reason = no_training_data(data, params["min_score"])
        if reason is not None:
            field = "min_score" if data.counts.get("below_score") else "kind"
            raise field_error(field, f"project {project_id}: {reason}")
    elif params.get("kind") == "label" and params.get("segmenter") is not None:
        params = {**params, "segmenter": _label_segmenter(session, project_id, params)}
    return params


def _label_segmenter(session: Session, project_id: int, params: dict[str, Any]) -> int:
    """The id of the model a label job names (422 naming `segmenter` unless the project's)."""
    wanted = params["segmenter"]
    if wanted == "active":
        found = session.execute(
            select(Segmenter.id).where(Segmenter.project_id == project_id, Segmenter.active)
        ).scalar()
        if found is None:
            raise field_error("segmenter", f"project {project_id} has no active segmenter")
        return int(found)
    row = session.get(Segmenter, wanted)
    if row is None or row.project_id != project_id:
        raise field_error("segmenter", f"segmenter {wanted} is not a model of project {project_id}")
    return int(row.id)


# --- versions ----------------------------------------------------------------------------------
def list_segmenters(
    session: Session, principal: Principal, *, project_id: int, offset: int, limit: int
) -> dict[str, Any]:
    """The project's model versions, newest first."""
    get_project_for(session, principal, project_id)
    stmt = select(Segmenter).where(Segmenter.project_id == project_id).order_by(Segmenter.id.desc())
    return paginate(session, stmt, offset=offset, limit=limit)


def get_segmenter(
    session: Session,
    principal: Principal,
    *,
    project_id: int,
    segmenter_id: int,
    write: bool = False,
) -> Segmenter:
    """One model version of a project the caller may see (404 otherwise; 403 to write)."""
    get_project_for(session, principal, project_id, write=write)
    row = session.get(Segmenter, segmenter_id)
    if row is None or row.project_id != project_id:
        raise NotFound(f"segmenter {segmenter_id} not found in project {project_id}")
    return row


def activate_segmenter(
    session: Session, principal: Principal, *, project_id: int, segmenter_id: int
) -> Segmenter:
    """Make this version the project's active segmenter (the others are not, any more)."""
    row = get_segmenter(
        session, principal, project_id=project_id, segmenter_id=segmenter_id, write=True
    )
    session.execute(
        update(Segmenter)
        .where(Segmenter.project_id == project_id, Segmenter.id != row.id)
        .values(active=False)
    )
    row.active = True
    session.commit()
    session.refresh(row)
    return row


def store_model(settings: Settings, state_dict: Any, manifest: dict[str, Any]) -> tuple[str, str]:
    """Save a trained model (models.segmenter.save_segmenter) into storage: (key, sha256 of
    the file)."""
    from models.segmenter import save_segmenter

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "segmenter.pt"
        save_segmenter(path, state_dict, manifest)
        data = path.read_bytes()
    return store_bytes(segmenters_dir(settings), data, suffix=".pt")


def add_segmenter(session: Session, **columns: Any) -> Segmenter:
    """A new model version row (in the caller's transaction); the project's first becomes its
    active one."""
    has_active = session.execute(
        select(func.count())
        .select_from(Segmenter)
        .where(Segmenter.project_id == columns["project_id"], Segmenter.active)
    ).scalar_one()
    row = Segmenter(active=not has_active, **columns)
    session.add(row)
    session.flush()
    return row


# --- a model in use ----------------------------------------------------------------------------
@dataclass
class _Loaded:
    predictor: Any
    lock: threading.Lock = field(default_factory=threading.Lock)


_LOADED: OrderedDict[str, _Loaded] = OrderedDict()
_LOADED_LOCK = threading.Lock()


def _loaded(settings: Settings, row: Segmenter) -> _Loaded:
    """The process's predictor of a model version (loaded once; the last PREDICTORS_KEPT
    kept). On a GPU where torch finds one."""
    from models.segmenter import load_segmenter

    key = f"{segmenters_dir(settings)}:{row.storage_key}"
    with _LOADED_LOCK:
        have = _LOADED.get(key)
        if have is not None:
            _LOADED.move_to_end(key)
            return have
    try:
        data = read_bytes(segmenters_dir(settings), row.storage_key)
    except FileNotFoundError as exc:
        raise NotFound(f"segmenter {row.id}: its weights file is missing") from exc
    loaded = _Loaded(load_segmenter(data))
    with _LOADED_LOCK:
        _LOADED[key] = loaded
        while len(_LOADED) > PREDICTORS_KEPT:
            _LOADED.popitem(last=False)
    return loaded


def predict_instances(settings: Settings, row: Segmenter, rgb: np.ndarray) -> list[Any]:
    """(H, W, 3) uint8 RGB -> the model's instances (models.segmenter.InstancePrediction:
    (H, W) bool mask, score), best first. One image at a time per model (the predictor holds
    the image it was given)."""
    loaded = _loaded(settings, row)
    with loaded.lock:
        loaded.predictor.set_image(rgb)
        found = list(loaded.predictor.predict())
    return sorted(found, key=lambda p: -float(p.score))


def segmenter_for_session(session: Session, principal: Principal, segmenter_id: int) -> Segmenter:
    """The model a planning session names at creation: one of a project the caller may read
    (422 naming `segmenter_id` otherwise: it is the body's field, not the path's)."""
    row = session.get(Segmenter, segmenter_id)
    project = None if row is None else session.get(Project, row.project_id)
    if row is None or project is None or project_role(session, principal, project) is None:
        raise field_error("segmenter_id", f"segmenter {segmenter_id} not found")
    return row


def segment_photo(
    session: Session, settings: Settings, segmenter_id: int, rgb: np.ndarray
) -> tuple[np.ndarray, dict[str, Any]]:
    """A planning observation's photo (H, W, 3) uint8 -> (H, W) bool: the union of the
    segmenter's instance masks (the line-graph perception then finds the DLOs in it: none or
    several are the session's 422s, as for a given mask), and what to record of it."""
    row = session.get(Segmenter, segmenter_id)
    if row is None:
        raise field_error("file", f"no DLO: the session's segmenter {segmenter_id} is gone")
    found = predict_instances(settings, row, rgb)
    mask = np.zeros(rgb.shape[:2], dtype=bool)
    for p in found:
        mask |= np.asarray(p.mask, dtype=bool)
    info = {
        "id": row.id,
        "weights_sha256": row.sha256,
        "instances": len(found),
        "scores": [round(float(p.score), 4) for p in found],
    }
    return mask, info


# --- downloads ---------------------------------------------------------------------------------
def public_manifest(row: Segmenter) -> dict[str, Any]:
    """The manifest as answered and exported: the stored one with the version's id and the
    sha256 of its weights file."""
    return {
        **(row.manifest or {}),
        "id": row.id,
        "project_id": row.project_id,
        "sha256": row.sha256,
    }


def postprocess_source(manifest: dict[str, Any]) -> str:
    """postprocess.py of the download: `InstancePrediction` and `group_instances` of
    models.segmenter (numpy only) with `segment`, which runs the TorchScript file as the
    service's predictor runs the network."""
    import inspect

    from models import segmenter as m

    head = POSTPROCESS_HEAD.format(
        threshold=float(manifest.get("threshold", m.DEFAULT_THRESHOLD)),
        bandwidth=float(manifest.get("bandwidth", m.DEFAULT_BANDWIDTH)),
    )
    body = inspect.getsource(m.InstancePrediction) + "\n\n" + inspect.getsource(m.group_instances)
    return head + body + POSTPROCESS_SEGMENT.format()


def export_zip(settings: Settings, row: Segmenter) -> bytes:
    """A zip of the TorchScript model (`segmenter.pt`), `postprocess.py`, `manifest.json` and
    a README, made once per model version and kept beside its weights."""
    from models.segmenter import export_torchscript

    folder = segmenters_dir(settings)
    cached = folder / "exports" / f"{row.sha256}.zip"
    if cached.exists():
        return cached.read_bytes()
    loaded = _loaded(settings, row)
    manifest = public_manifest(row)
    manifest["torchscript"] = {
        "file": "segmenter.pt",
        "input": "x (1, 3, H, W) float32 RGB in [0, 1], any H and W",
        "outputs": ["prob (1, 1, H, W) in [0, 1]", "embedding (1, E, H, W)"],
        "postprocess": "postprocess.group_instances(prob[0, 0], embedding[0], threshold, "
        "bandwidth) or postprocess.segment(model, rgb, manifest)",
        "torch": __import__("torch").__version__,
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "segmenter.pt"
        with loaded.lock:
            export_torchscript(loaded.predictor, path)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.write(path, "segmenter.pt")
            zf.writestr("postprocess.py", postprocess_source(manifest))
            zf.writestr("manifest.json", json.dumps(manifest, indent=2, sort_keys=True))
            zf.writestr(
                "README.txt",
                EXPORT_README.format(id=row.id, name=row.name, project_id=row.project_id),
            )
    data = buf.getvalue()
    cached.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = cached.with_suffix(f".{threading.get_ident()}.tmp")
    tmp_path.write_bytes(data)
    tmp_path.replace(cached)
    return data


def curve_png(row: Segmenter) -> bytes:
    """The training curve as a PNG: the losses (left axis) and IoUs (right axis) of the
    curve's entries over epochs (counters such as `epochs` or `seconds` are not drawn); 404
    for a version without a curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = [p for p in (row.curve or []) if isinstance(p, dict)]
    if not points:
        raise NotFound(f"segmenter {row.id} has no training curve")
    x = [p.get("epoch", k + 1) for k, p in enumerate(points)]
    series = sorted(
        {
            k
            for p in points
            for k, v in p.items()
            if ("loss" in k.lower() or "iou" in k.lower())
            and isinstance(v, int | float)
            and not isinstance(v, bool)
        }
    )
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax_iou = ax.twinx()
    for k, name in enumerate(series):  # one colour per series across both axes
        target = ax_iou if "iou" in name.lower() else ax
        ys = [np.nan if p.get(name) is None else p[name] for p in points]
        target.plot(x, ys, label=name, marker=".", color=f"C{k}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax_iou.set_ylabel("IoU")
    ax_iou.set_ylim(0, 1)
    handles = ax.get_legend_handles_labels()
    handles_iou = ax_iou.get_legend_handles_labels()
    ax.legend(handles[0] + handles_iou[0], handles[1] + handles_iou[1], fontsize=8)
    ax.set_title(f"segmenter {row.id} {row.name}".strip())
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def image_rows(session: Session, image_ids: list[int]) -> dict[int, Image]:
    """Image rows by id (the train job's and the pre-label job's inputs)."""
    rows: dict[int, Image] = {}
    for i in range(0, len(image_ids), 500):
        stmt = select(Image).where(Image.id.in_(image_ids[i : i + 500]))
        rows.update({im.id: im for im in session.execute(stmt).scalars()})
    return rows
