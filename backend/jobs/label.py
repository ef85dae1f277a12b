"""The `label` job: project every instance into every image, correct, and make the masks.

A job over many images splits its per-image stages (pass 1, the polish) into `label-chunk`
jobs that any worker takes (`label_chunks`); the refinement across views and the write stay in
the job itself.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable, Generator, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from sqlalchemy import delete, select

from backend.imaging import decode_rgb
from backend.jobs.context import JobContext, JobInputError, keep_present
from backend.jobs.label_chunks import (
    ChunkedDetections,
    ChunkFailed,
    Fanout,
    check_parent,
    fans_out,
    pack_detections,
    pack_instances,
    pack_refined,
    pack_task,
    pack_view,
    rows_result,
    split,
    stop_chunks,
    unpack_array,
    unpack_instances,
    unpack_refined,
    unpack_task,
    unpack_view,
)
from backend.orm import Annotation, Camera, Image, Instance, Mask, Project, Refinement
from backend.schemas_labeling import LabelJobParams
from backend.services.calibration import calibration_of
from backend.services.cameras import camera_intrinsics
from backend.services.correction import get_corrector
from backend.services.instances import centrelines_in_robot_frame
from backend.services.recordings import calibrations_by_recording
from backend.services.reviews import decided_keys
from backend.storage import read_bytes
from workers.labeling.coco import encode_rle, rle_area, rle_bbox
from workers.labeling.geometry import Intrinsics
from workers.labeling.multiview import RefineResult
from workers.labeling.pipeline import (
    Annotation2D,
    Instance3D,
    label_image,
)
from workers.labeling.processes import CorrectorProcesses, shared_processes
from workers.labeling.refine_options import RefineOptions
from workers.labeling.threads import default_threads, ordered_map
from workers.labeling.views import (
    LazyView,
    ViewData,
    correct_and_refine,
    correct_views,
    refined_view_masks,
)
from workers.viewing.scene import refinement_record

if TYPE_CHECKING:
    from workers.labeling.correction import CnnCorrector

log = logging.getLogger("dlolab.jobs.label")

# what a Mask row references (write_masks skips the rows whose reference was deleted)
MASK_REFS = {"image_id": Image, "instance_id": Instance, "annotation_id": Annotation}
DECODED_CACHE_BYTES = 512 << 20  # decoded images a label job keeps for reuse, at most
# a job whose polish is split: each refinement round's CNN views in at most this many chunks
REFINE_CHUNKS = 4

_Item = TypeVar("_Item")


def instances_in_robot_frame(
    project: Project, rows: list[Instance], calib: dict[str, Any] | None = None
) -> list[Instance3D]:
    """Pen points -> robot frame -> centreline (diameter/2 below the touched tops), with
    `calib` (a recording's calibration; None: the project's)."""
    return centrelines_in_robot_frame(rows, calibration_of(project) if calib is None else calib)


def spread_views(indices: list[int], limit: int) -> list[int]:
    """At most `limit` of `indices`, evenly spread along the recording (all when limit <= 0)."""
    if limit <= 0 or len(indices) <= limit:
        return list(indices)
    picks = np.unique(np.round(np.linspace(0, len(indices) - 1, limit)).astype(int))
    return [indices[i] for i in picks]


def mask_row(
    m: Any,
    image_id: int,
    categories: dict[int, str],
    common: dict[str, Any],
    *,
    correction: str,
    refined: bool,
) -> dict[str, Any]:
    """One LabelMask -> the column values of its Mask row: `common` (project, job, model...)
    plus this mask's; `categories` by instance id (2D annotations: by -id); refined: the
    instance masks come from the multi-view refinement."""
    rle = encode_rle(m.mask)
    inst = m.source == "instance"
    return dict(
        common,
        image_id=image_id,
        source=m.source,
        instance_id=m.source_id if inst else None,
        annotation_id=None if inst else m.source_id,
        category=categories[m.source_id if inst else -m.source_id],
        rle=rle,
        area=rle_area(rle),
        bbox=rle_bbox(rle),
        score=float(m.score),
        correction=correction + ("+refine" if refined and inst else ""),
        # the mask-building stage's decisions (crossings, hidden stretches, edges), then depth
        info=dict(getattr(m, "info", None) or {})
        | ({"depth_m": m.depth} if m.depth is not None else {}),
    )


def label_processes(
    runtime: Any, corrector: CnnCorrector | None, threads: int
) -> CorrectorProcesses | None:
    """The worker processes a label job runs its CNN work in, started once per process (on 2
    cores two processes do 2x the work of one, two threads 1.3-1.5x: the GIL); None (threads)
    with DLOLAB_JOB_POOL=threads, one worker, no corrector, or where processes cannot start."""
    if corrector is None or threads < 2 or runtime.settings.job_pool != "processes":
        return None
    try:
        return shared_processes(corrector, threads)
    except (RuntimeError, OSError) as exc:
        log.info("label.processes_unavailable reason=%s; using threads", exc)
        return None


def start_label_processes(runtime: Any) -> None:
    """Start the label jobs' worker processes now (a worker at start-up: its first job then
    does not wait the ~2-3 s they take)."""
    if runtime.settings.job_pool == "processes":
        threads = runtime.settings.job_threads or default_threads()
        label_processes(runtime, get_corrector(runtime) if threads > 1 else None, threads)


def _cancellable(results: Iterator[_Item]) -> Generator[_Item, None, None]:
    """A workers ordered map's results (`ordered_map`, `CorrectorProcesses.map`) as the
    generators they are (typed Iterator there): closing one cancels the work not started."""
    return cast(Generator[_Item, None, None], results)


def _mapped(
    results: Generator[Any, None, None], fn: Callable[[int, Any], Any]
) -> Generator[Any, None, None]:
    """fn(i, result) for each of `results`; closing this closes `results` (cancels its work)."""
    with closing(results):
        for i, r in enumerate(results):
            yield fn(i, r)


Row = dict[str, Any]  # the column values of one Mask row
Task = tuple[int, str | None, dict[str, Any]]  # pass 1: (image id, key to load, label_image args)
View = tuple[int, str, Intrinsics, np.ndarray]  # refined: (image id, key, intr, T_robot_camera)


@dataclass
class LabelInputs:
    """What a label job reads from the database, once: the images (in id order, or only
    `image_ids`), their cameras' intrinsics, the 3D instances in the robot frame, the 2D
    annotations by image id, and the category of each (instances by id, annotations by -id)."""

    project_id: int
    calib: dict[str, Any]
    images: list[Image]
    cameras: dict[int, Intrinsics]
    instances: list[Instance3D]
    annotations: dict[int, list[Annotation2D]]
    categories: dict[int, str]
    # recording id (None: the default) -> its calibration and its instances in the robot frame
    recordings: dict[int | None, tuple[dict[str, Any], list[Instance3D]]] = field(
        default_factory=dict
    )


def load_inputs(ctx: JobContext, params: LabelJobParams) -> LabelInputs:
    """Read the job's project: images, cameras, instances and annotations."""
    if ctx.project_id is None:
        raise JobInputError("a label job needs a project")
    with ctx.runtime.session_factory() as s:
        project = s.get(Project, ctx.project_id)
        if project is None:
            raise JobInputError(f"project {ctx.project_id} not found")
        stmt = select(Image).where(Image.project_id == project.id).order_by(Image.id)
        if params.image_ids:
            stmt = stmt.where(Image.id.in_(params.image_ids))
        images = list(s.execute(stmt).scalars())
        cameras = {
            c.id: camera_intrinsics(c)
            for c in s.execute(select(Camera).where(Camera.project_id == project.id)).scalars()
        }
        inst_rows = list(
            s.execute(
                select(Instance).where(Instance.project_id == project.id).order_by(Instance.id)
            ).scalars()
        )
        categories = {i.id: i.category for i in inst_rows}
        calibs = calibrations_by_recording(s, project)
        recordings = {
            rid: (calib, instances_in_robot_frame(project, rows, calib))
            for rid, calib in calibs.items()
            if (rows := [i for i in inst_rows if i.recording_id == rid])
            or any(im.recording_id == rid for im in images)
        }
        annotations: dict[int, list[Annotation2D]] = defaultdict(list)
        for a in s.execute(select(Annotation).where(Annotation.project_id == project.id)).scalars():
            annotations[a.image_id].append(
                Annotation2D(id=a.id, uv=np.asarray(a.points, float), width_px=a.width_px)
            )
            categories[-a.id] = a.category
        return LabelInputs(
            project_id=project.id,
            calib=calibration_of(project),
            images=images,
            cameras=cameras,
            instances=instances_in_robot_frame(project, inst_rows),
            annotations=annotations,
            categories=categories,
            recordings=recordings,
        )


class ImageLoader:
    """Decodes stored images by key -> (H, W, 3) uint8 RGB; keeps the decoded images whose keys
    are in `keep` (the refinement's views: the CNN looks at them up to 3 times)."""

    def __init__(self, images_dir: Path) -> None:
        self.images_dir = images_dir
        self.keep: set[str] = set()
        self._decoded: dict[str, np.ndarray] = {}

    def __call__(self, key: str) -> np.ndarray:
        img = self._decoded.get(key)
        if img is None:
            img = decode_rgb(read_bytes(self.images_dir, key))
            if key in self.keep:
                self._decoded[key] = img
        return img

    def clear(self) -> None:
        self._decoded.clear()


@dataclass
class LabelRun:
    """One label job's inputs, options and means (corrector, threads or processes, image
    loader), shared by its stages."""

    ctx: JobContext
    params: LabelJobParams
    inputs: LabelInputs
    corrector: CnnCorrector | None
    threads: int
    procs: CorrectorProcesses | None
    load: ImageLoader
    refine: bool = field(init=False)
    common: dict[str, Any] = field(init=False)  # the columns every Mask row of this job shares

    def __post_init__(self) -> None:
        self.refine = (
            self.params.refine and self.corrector is not None and bool(self.inputs.instances)
        )
        self.common = dict(
            project_id=self.inputs.project_id,
            origin="machine",
            model=self.model,
            weights_sha256=self.weights_sha256,
            job_id=self.ctx.job_id,
        )

    @property
    def used(self) -> str:
        """The correction the masks get: "cnn", or "none" (asked for, or no corrector)."""
        return "cnn" if self.corrector is not None else "none"

    @property
    def model(self) -> str | None:
        return getattr(self.corrector, "model_name", None) if self.corrector else None

    @property
    def weights_sha256(self) -> str | None:
        return getattr(self.corrector, "weights_sha256", None) if self.corrector else None

    def rows_of(self, image_id: int, masks: list[Any], *, refined: bool = False) -> list[Row]:
        """Masks -> Mask rows (RLE-encoded where they are made, in the worker threads)."""
        return [
            mask_row(
                m,
                image_id,
                self.inputs.categories,
                self.common,
                correction=self.used,
                refined=refined,
            )
            for m in masks
        ]

    def label_task(self, task: Task) -> list[Row]:
        """Pass 1 for one image (in a thread): label it, correcting where it has pixels."""
        image_id, key, args = task
        pixels = self.load(key) if key is not None else None
        masks = label_image(
            **args, image=pixels, correct=self.corrector if pixels is not None else None
        )
        return self.rows_of(image_id, masks)


def start_run(ctx: JobContext, params: LabelJobParams, inputs: LabelInputs) -> LabelRun:
    """The corrector (with correction "cnn", where one loads) and the threads or processes."""
    corrector = get_corrector(ctx.runtime) if params.correction == "cnn" else None
    threads = ctx.runtime.settings.job_threads or default_threads()
    return LabelRun(
        ctx=ctx,
        params=params,
        inputs=inputs,
        corrector=corrector,
        threads=threads,
        procs=label_processes(ctx.runtime, corrector, threads),
        load=ImageLoader(ctx.runtime.settings.images_dir),
    )


@dataclass
class LabelPlan:
    """What each image gets: pass-1 `tasks` (per-image labelling: the 2D annotations, and with
    no refinement the 3D instances), and with refinement the posed `views` refined together,
    each with a loader where the CNN looks at it (an even spread of `refine_views`)."""

    tasks: list[Task]
    views: list[View]
    loaders: list[Callable[[], np.ndarray] | None]


def plan_views(run: LabelRun) -> LabelPlan:
    """Split the images into pass-1 tasks and refined views; mark the CNN's views to keep
    decoded (for all the refinement rounds and the polish, up to DECODED_CACHE_BYTES)."""
    images, cameras, instances = run.inputs.images, run.inputs.cameras, run.inputs.instances
    T_fc = np.asarray(run.inputs.calib["T_flange_camera"], dtype=np.float64)
    is_posed = [im.camera_id in cameras and im.T_robot_flange is not None for im in images]
    posed_ids = [k for k, p in enumerate(is_posed) if p]
    chosen = set(spread_views(posed_ids, run.params.refine_views)) if run.refine else set()
    budget = DECODED_CACHE_BYTES
    for k in sorted(chosen):
        budget -= images[k].width * images[k].height * 3
        if budget < 0:
            break
        run.load.keep.add(images[k].storage_key)
    plan = LabelPlan(tasks=[], views=[], loaders=[])
    for k, image in enumerate(images):
        intr = cameras.get(image.camera_id) if image.camera_id else None
        posed = is_posed[k]
        T_rc = np.asarray(image.T_robot_flange, float) @ T_fc if posed else None
        anns = run.inputs.annotations.get(image.id, [])
        # (posed: intr and T_rc are known; their checks only narrow the types)
        if run.refine and posed and instances and intr is not None and T_rc is not None:
            plan.views.append((image.id, image.storage_key, intr, T_rc))
            plan.loaders.append(partial(run.load, image.storage_key) if k in chosen else None)
            posed = False  # its instance masks come from the refined geometry (polish_views)
        if (posed and instances) or anns:
            args = dict(
                image_shape=(image.height, image.width),
                intr=intr if posed else None,
                T_robot_camera=T_rc,
                instances=instances if posed else [],
                annotations=anns,
            )
            key = image.storage_key if run.corrector is not None else None
            plan.tasks.append((image.id, key, args))
    return plan


def label_each_image(run: LabelRun, plan: LabelPlan) -> dict[int, list[Row]]:
    """Pass 1: the tasks' masks (corrected by the CNN where there is one), by image id."""
    tasks = plan.tasks
    if run.procs is not None:
        work = _mapped(
            _cancellable(
                run.procs.labelled(
                    (args, None if key is None else run.load(key)) for _, key, args in tasks
                )
            ),
            lambda j, masks: run.rows_of(tasks[j][0], masks),
        )
    else:
        work = _cancellable(ordered_map(run.label_task, tasks, threads=run.threads))
    per_image: dict[int, list[Row]] = {}
    # (closing: a cancelled job's exception stops the pending work at once)
    with closing(work) as done:
        for j, (task, rows_j) in enumerate(zip(tasks, done, strict=True)):
            per_image[task[0]] = rows_j
            run.ctx.progress(
                (j + 1) / len(tasks) * (0.2 if plan.views else 0.99), f"image {j + 1}/{len(tasks)}"
            )
    return per_image


def _key_of(key: str) -> Callable[[], Any]:
    """A LazyView loader that gives the image's storage key (`ChunkedDetections` sends keys)."""
    return lambda: key


def refine_across_views(
    run: LabelRun, plan: LabelPlan, fan: Fanout | None = None
) -> tuple[RefineResult, dict[str, Any]]:
    """Correct the views the CNN looks at and refine the instances and poses across all views
    (`correct_and_refine`); returns the result and the job result's "refinement" summary. With
    `fan`, each round's CNN views are corrected in chunk jobs (`ChunkedDetections`)."""
    p = run.params
    if run.corrector is None:  # run.refine (plan.views) needs one
        raise RuntimeError("refining across views needs the corrector")
    views = [
        LazyView(intr, T, ld) for (_, _, intr, T), ld in zip(plan.views, plan.loaders, strict=True)
    ]
    processes: Any = run.procs
    if fan is not None:
        views = [
            LazyView(intr, T, None if ld is None else _key_of(key))
            for (_, key, intr, T), ld in zip(plan.views, plan.loaders, strict=True)
        ]
        processes = ChunkedDetections(fan, run.corrector, chunk_base(run), chunks=REFINE_CHUNKS)
    res = correct_and_refine(
        views,
        run.inputs.instances,
        run.corrector,
        rounds=p.refine_rounds,
        extra_rounds=p.refine_extra_rounds,
        options=RefineOptions(table_z=run.inputs.calib["table_z"]),
        progress=lambda f: run.ctx.progress(0.2 + 0.65 * f, "correcting and refining views"),
        threads=run.threads,
        processes=processes,
    )
    info = {
        "fallback": res.fallback,
        "inlier_fraction": float(res.inlier_fraction),
        "views": len(plan.views),
        "rounds": int(res.stats.get("rounds", p.refine_rounds)),
        "median_view_rms_px": float(np.nanmedian(res.per_view_rms_px))
        if len(res.per_view_rms_px)
        else None,
        # the largest of the views' own pose corrections (the reported flange poses' errors)
        "max_view_correction_deg": max(res.stats.get("view_rotation_deg") or [0.0]),
        "max_view_correction_mm": 1000 * max(res.stats.get("view_translation_m") or [0.0]),
    }
    return res, info


def polish_views(
    run: LabelRun, plan: LabelPlan, res: RefineResult, per_image: dict[int, list[Row]]
) -> None:
    """Pass 2: every refined view's instance masks, put before its pass-1 rows in `per_image`.
    Polish: one more CNN pass in every view from the refined geometry (within a pixel or two of
    the DLO now); off, the masks are the refined 3D tubes. A refinement that fell back refined
    nothing: each view then gets its own CNN correction."""
    own_cnn = run.params.polish or res.fallback is not None
    refined = res.fallback is None
    views = plan.views

    def view_rows(k: int) -> list[Row]:
        image_id, key, intr, _ = views[k]
        pixels = run.load(key) if own_cnn else None
        correct = run.corrector if own_cnn else None
        masks = refined_view_masks(res, k, intr, image=pixels, correct=correct)
        return run.rows_of(image_id, masks, refined=refined)

    if run.procs is not None:
        items = (
            (res, k, intr, run.load(key) if own_cnn else None, own_cnn)
            for k, (_, key, intr, _) in enumerate(views)
        )
        work = _mapped(
            _cancellable(run.procs.refined_masks(items)),
            lambda k, masks: run.rows_of(views[k][0], masks, refined=refined),
        )
    else:
        work = _cancellable(ordered_map(view_rows, range(len(views)), threads=run.threads))
    with closing(work) as done:
        for k, rows_k in enumerate(done):
            image_id = views[k][0]
            per_image[image_id] = rows_k + per_image.get(image_id, [])
            run.ctx.progress(0.85 + 0.14 * (k + 1) / len(views), f"masks {k + 1}/{len(views)}")
    run.load.clear()


def write_masks(
    run: LabelRun,
    per_image: dict[int, list[Row]],
    refinement: dict[str, Any] | list[dict[str, Any]] | None = None,
) -> int:
    """In one transaction, the new masks replace the pending machine masks of the job's images
    (or nothing changes), and with `refinement` (`refinement_record`: what the multi-view
    refinement found; one per recording refined) a Refinement row records it; returns how many
    masks were written. A machine mask a person decided (accepted or rejected) is kept, and no
    new mask is written for its DLO in its image (backend.services.reviews)."""
    rows = [row for image_rows in per_image.values() for row in image_rows]
    records = refinement if isinstance(refinement, list) else [refinement] if refinement else []
    with run.ctx.runtime.session_factory.begin() as s:
        # fenced: only the attempt that owns the job writes (a reaped one that resumed does not)
        run.ctx.fenced(s)
        for record in records:
            s.add(Refinement(project_id=run.inputs.project_id, job_id=run.ctx.job_id, **record))
        # an instance, annotation or image deleted while the job ran: its masks are skipped
        # (named in the result), not a foreign-key failure (before the delete: no deadlock)
        rows, skipped = keep_present(s, rows, MASK_REFS)
        if skipped:
            run.ctx.report["skipped"] = skipped
        ids = [im.id for im in run.inputs.images]
        for chunk in range(0, len(ids), 500):
            s.execute(
                delete(Mask).where(
                    Mask.image_id.in_(ids[chunk : chunk + 500]),
                    Mask.origin == "machine",
                    Mask.review == "pending",
                )
            )
        # (after the delete: a decision committed meanwhile is seen, one racing it waits)
        if kept := decided_keys(s, ids):
            rows = [r for r in rows if _mask_key(r) not in kept]
        s.add_all([Mask(**row) for row in rows])
    return len(rows)


def _mask_key(row: Row) -> tuple[int, str, int | None]:
    """(image id, source, instance or annotation id) of a Mask row's values."""
    inst = row["source"] == "instance"
    return row["image_id"], row["source"], row["instance_id"] if inst else row["annotation_id"]


def label_result(
    run: LabelRun,
    *,
    masks: int,
    refined: bool,
    refinement: dict[str, Any],
    seconds: float,
    stages: dict[str, float],
) -> dict[str, Any]:
    """The job's JSON result: counts, what corrected and refined, and the timings."""
    images = len(run.inputs.images)
    return {
        "images": images,
        "masks": masks,
        "correction": run.used,
        "correction_requested": run.params.correction,
        "refined": refined,
        "refinement": refinement,
        "model": run.model,
        "weights_sha256": run.weights_sha256,
        # the corrector encoder's precision: float32, bfloat16 or int8 (DLOLAB_CORRECTOR_DTYPE)
        "network_dtype": getattr(run.corrector, "precision", None),
        "seconds": round(seconds, 3),
        "images_per_s": round(images / max(seconds, 1e-9), 2),
        "threads": run.threads,
        "pool": "processes" if run.procs is not None else "threads",
        "stage_seconds": {k: round(v, 3) for k, v in stages.items()},
    }


@contextmanager
def timed(stages: dict[str, float], name: str, t0: float | None = None) -> Iterator[None]:
    """stages[name] = the seconds the block took (from t0 where given)."""
    start = time.perf_counter() if t0 is None else t0
    yield
    stages[name] = stages.get(name, 0.0) + time.perf_counter() - start  # (parts add up)


def chunk_base(run: LabelRun) -> dict[str, Any]:
    """What every chunk of this job carries: the job's options and the categories."""
    return {
        "label": run.params.model_dump(),
        "categories": [[k, v] for k, v in run.inputs.categories.items()],
    }


def gathered_rows(run: LabelRun, results: list[dict[str, Any]]) -> list[tuple[int, list[Row]]]:
    """The chunks' Mask rows by image, in order, with this job's common columns; ChunkFailed
    where a chunk's corrector was not this job's (the masks would depend on the split)."""
    out = []
    for k, r in enumerate(results):
        if r.get("weights_sha256") != run.weights_sha256:
            raise ChunkFailed(
                f"chunk {k + 1} ran the corrector weights {r.get('weights_sha256')}, this job "
                f"{run.weights_sha256}: every worker must load the same weights"
            )
        out += [
            (image_id, [dict(row, **run.common) for row in rows]) for image_id, rows in r["rows"]
        ]
    return out


def label_each_image_in_chunks(run: LabelRun, plan: LabelPlan, fan: Fanout) -> dict[int, list[Row]]:
    """Pass 1 in chunk jobs of `label_chunk_images` tasks: the masks `label_each_image` makes."""
    size = run.ctx.runtime.settings.label_chunk_images
    base = dict(chunk_base(run), instances=pack_instances(run.inputs.instances))
    payloads = [
        dict(base, tasks=[pack_task(t) for t in plan.tasks[a:b]])
        for a, b in split(len(plan.tasks), size)
    ]
    results = fan.run("label", payloads, band=(0.0, 0.2 if plan.views else 0.99))
    return dict(gathered_rows(run, results))


def polish_views_in_chunks(
    run: LabelRun, plan: LabelPlan, res: RefineResult, per_image: dict[int, list[Row]], fan: Fanout
) -> None:
    """Pass 2 in chunk jobs of `label_chunk_images` views: what `polish_views` puts in
    per_image (each chunk gets its views' share of the refined geometry)."""
    run.load.clear()
    size = run.ctx.runtime.settings.label_chunk_images
    payloads = [
        dict(
            chunk_base(run),
            views=[pack_view(v) for v in plan.views[a:b]],
            refined=pack_refined(res, a, b),
        )
        for a, b in split(len(plan.views), size)
    ]
    for image_id, rows in gathered_rows(run, fan.run("polish", payloads, band=(0.85, 0.99))):
        per_image[image_id] = rows + per_image.get(image_id, [])


def start_fanout(run: LabelRun, plan: LabelPlan) -> Fanout | None:
    """The job's chunk rounds where a stage has at least two chunks' worth (None: one piece)."""
    size = run.ctx.runtime.settings.label_chunk_images
    total = sum(
        len(split(len(items), size))
        for items in (plan.tasks, plan.views)
        if fans_out(len(items), size)
    )
    return Fanout(run.ctx, total=total) if total else None


def pass_one(run: LabelRun, plan: LabelPlan, fan: Fanout | None) -> dict[int, list[Row]]:
    """Pass 1 (`label_each_image`), in chunk jobs where it fans out."""
    if fan is not None and fans_out(len(plan.tasks), run.ctx.runtime.settings.label_chunk_images):
        return label_each_image_in_chunks(run, plan, fan)
    return label_each_image(run, plan)


def refine_and_polish(
    run: LabelRun,
    plan: LabelPlan,
    fan: Fanout | None,
    per_image: dict[int, list[Row]],
    stages: dict[str, float],
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """With views: the refinement across them, then pass 2 (`polish_views`); where the
    views fan out, the refinement rounds' CNN views and the polish in chunk jobs; returns the
    result's "refinement" and the Refinement row's values (`refinement_record`; None without
    views)."""
    if not plan.views:
        return {}, None
    size = run.ctx.runtime.settings.label_chunk_images
    views_fan = fan if fan is not None and fans_out(len(plan.views), size) else None
    with timed(stages, "correct_and_refine"):
        res, refinement = refine_across_views(run, plan, views_fan)
    with timed(stages, "polish" if run.params.polish else "tube_masks"):
        if views_fan is not None:
            polish_views_in_chunks(run, plan, res, per_image, views_fan)
        else:
            polish_views(run, plan, res, per_image)
    refinement["polished"] = run.params.polish
    record = refinement_record(res, [v[0] for v in plan.views], [v[3] for v in plan.views])
    return refinement, record


class _Share:
    """A job context whose progress is one part's share (lo..hi) of the job's bar; all else
    is the job's context (a label job over several recordings runs each as a part)."""

    def __init__(self, ctx: JobContext, lo: float, hi: float) -> None:
        self._ctx, self._lo, self._hi = ctx, lo, hi

    def progress(self, fraction: float, message: str = "") -> None:
        f = min(max(float(fraction), 0.0), 1.0)
        self._ctx.progress(self._lo + (self._hi - self._lo) * f, message)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctx, name)


def recording_runs(run: LabelRun) -> list[tuple[int | None, LabelRun]]:
    """The job by recording (None: the default one): each part labels its own images with its
    recording's calibration and its instances only (an instance labels only its own
    recording's images; 2D annotations go with their image). Images all in one recording: one
    part, with the job's own context."""
    groups: dict[int | None, list[Image]] = defaultdict(list)
    for image in run.inputs.images:
        groups[image.recording_id].append(image)
    if not groups or not run.inputs.recordings:
        return [(None, run)]
    parts = []
    n = len(groups)
    for k, (rid, images) in enumerate(groups.items()):
        calib, instances = run.inputs.recordings.get(rid, (run.inputs.calib, []))
        inputs = replace(run.inputs, calib=calib, images=images, instances=instances)
        share = run.ctx if n == 1 else _Share(run.ctx, k / n, (k + 1) / n)
        parts.append((rid, replace(run, inputs=inputs, ctx=cast(JobContext, share))))
    return parts


def run_label(ctx: JobContext) -> dict[str, Any]:
    """Label the project's images, recording by recording; the pending machine masks of
    earlier label jobs on these images are replaced (decided ones kept: `write_masks`)."""
    t0 = time.perf_counter()
    stages: dict[str, float] = {}
    params = LabelJobParams.model_validate(ctx.params)
    if params.segmenter is not None:  # pre-labelling with a trained segmenter instead
        from backend.jobs.prelabel import run_prelabel

        return run_prelabel(ctx, params)
    run = start_run(ctx, params, load_inputs(ctx, params))
    per_image: dict[int, list[Row]] = {}
    records: list[dict[str, Any]] = []
    by_recording: list[dict[str, Any]] = []
    fans: list[Fanout | None] = []
    refinement: dict[str, Any] = {}
    try:
        for rid, part in recording_runs(run):  # (one part: the images all in one recording)
            plan = plan_views(part)
            fan = start_fanout(part, plan)
            fans.append(fan)
            with timed(stages, "load_and_pass_one", None if by_recording else t0):
                per_image.update(pass_one(part, plan, fan))
            part_refinement, record = refine_and_polish(part, plan, fan, per_image, stages)
            refinement = refinement or part_refinement
            records += [record] if record is not None else []
            by_recording.append(
                {
                    "recording_id": rid,
                    "images": len(part.inputs.images),
                    "refinement": part_refinement,
                }
            )
        with timed(stages, "write"):
            masks = write_masks(run, per_image, records)
    except Exception:
        if any(f is not None for f in fans):  # (a failed or cancelled job's chunks stop too)
            stop_chunks(ctx)
        raise
    result = label_result(
        run,
        masks=masks,
        refined=bool(records),
        refinement=refinement,
        seconds=time.perf_counter() - t0,
        stages=stages,
    )
    if len(by_recording) > 1:
        result["recordings"] = by_recording
    if fans and fans[0] is not None:
        result["chunks"] = fans[0].summary(ctx.runtime.settings.label_chunk_images)
    return result


def detect_views(
    run: LabelRun,
    views: list[tuple[str, Intrinsics, np.ndarray]],
    insts: list[Instance3D],
    *,
    single: bool,
) -> list[dict]:
    """A refinement round's corrections of these views (key, intrinsics, T_robot_camera), as
    `correct_and_refine` makes them (`correct_views`; single: `single_pass`), in order."""
    if run.corrector is None:
        raise JobInputError("a refinement chunk needs the corrector (no weights here)")
    corr = run.corrector.single_pass() if single else run.corrector

    def detect(view: tuple[str, Intrinsics, np.ndarray]) -> dict:
        key, intr, T = view
        return correct_views([ViewData(run.load(key), intr, T)], insts, corr)[0]

    if run.procs is not None:
        items = ((run.load(key), intr, T, insts, single) for key, intr, T in views)
        work = _cancellable(run.procs.detections(items))
    else:
        work = _cancellable(ordered_map(detect, views, threads=run.threads))
    dets = []
    with closing(work) as done:
        for k, det in enumerate(done):
            dets.append(det)
            run.ctx.progress((k + 1) / len(views), f"view {k + 1}/{len(views)}")
    return dets


def chunk_work(run: LabelRun, stage: str, p: dict[str, Any]) -> dict[str, Any]:
    """A chunk's own work by stage -> its result's "rows" (pass 1, the polish) or
    "detections" (a refinement round)."""
    per_image: dict[int, list[Row]] = {}
    if stage == "label":
        tasks = [unpack_task(t, run.inputs.instances) for t in p["tasks"]]
        per_image = label_each_image(run, LabelPlan(tasks=tasks, views=[], loaders=[]))
        return {"images": len(per_image), "rows": rows_result(per_image)}
    if stage == "polish":
        views = [unpack_view(v) for v in p["views"]]
        res = unpack_refined(p["refined"])
        polish_views(run, LabelPlan(tasks=[], views=views, loaders=[]), res, per_image)
        return {"images": len(per_image), "rows": rows_result(per_image)}
    views_t = [
        (v["key"], Intrinsics.from_dict(v["intr"]), unpack_array(v["T"])) for v in p["views"]
    ]
    dets = detect_views(run, views_t, run.inputs.instances, single=bool(p["single"]))
    return {"images": len(views_t), "detections": [pack_detections(d) for d in dets]}


def run_label_chunk(ctx: JobContext) -> dict[str, Any]:
    """One chunk of a label job (`label_chunks`): pass 1 of its tasks ("label"), a refinement
    round's corrections of its views ("refine-<round>") or the polish of its views ("polish")
    -> what it made, and the corrector that made it."""
    t0 = time.perf_counter()
    p = ctx.params
    check_parent(ctx, p.get("parent_id"))
    params = LabelJobParams.model_validate(p["label"])
    stage = str(p.get("stage"))
    if stage not in ("label", "polish") and not stage.startswith("refine-"):
        raise JobInputError(f"label-chunk: unknown stage {stage!r}")
    packed = p["refined"]["instances"] if stage == "polish" else p["instances"]
    inputs = LabelInputs(
        project_id=ctx.project_id or 0,
        calib={},
        images=[],
        cameras={},
        instances=unpack_instances(packed),
        annotations={},
        categories={int(k): v for k, v in p["categories"]},
    )
    run = start_run(ctx, params, inputs)
    return {
        "stage": stage,
        **chunk_work(run, stage, p),
        "model": run.model,
        "weights_sha256": run.weights_sha256,
        "network_dtype": getattr(run.corrector, "precision", None),
        "threads": run.threads,
        "seconds": round(time.perf_counter() - t0, 3),
    }
