"""Label jobs across workers: a label job's per-image stages as chunk jobs any worker takes.

The `label` job (the parent) plans its work, then writes one `label-chunk` job per run of
`label_chunk_images` images (`jobs.parent_id` = the parent), commits and enqueues them. Any
worker on the queue takes one by the runner's claim (it runs exactly once an attempt), and the
parent runs the queued ones itself, so one worker alone still finishes the job. A chunk's
params hold everything it labels (arrays as their exact bytes) and its result the Mask rows it
made: a dead worker's chunk is requeued by the reaper and retried alone, a retried parent
adopts the chunks it had already made, and the masks are the same whatever the split. Only the
parent writes masks, once. This module owns the chunk rows and the codec; `label` the stages.
"""

from __future__ import annotations

import base64
import json
import logging
import time
from collections.abc import Generator, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select, update

from backend.jobs.context import JobCancelled, JobContext, JobInputError
from backend.orm import Job, utcnow
from workers.labeling.geometry import Intrinsics
from workers.labeling.multiview import RefineResult
from workers.labeling.pipeline import Annotation2D, Instance3D

log = logging.getLogger("dlolab.jobs.label")

CHUNK_KIND = "label-chunk"
POLL_S = 0.1  # how often a parent with no queued chunk left looks at its chunks again
# the columns every Mask row of a job shares: the parent sets its own on the chunks' rows
COMMON_COLUMNS = ("project_id", "origin", "model", "weights_sha256", "job_id")
DONE = ("succeeded", "failed", "cancelled")


class ChunkFailed(RuntimeError):
    """A chunk failed for good (or was cancelled alone): its parent fails with the reason."""


# --- the codec: exact, JSON-safe (no NaN), arrays as their bytes -------------------------------
def pack_array(a: np.ndarray) -> dict[str, Any]:
    """An array -> {"dtype", "shape", "b64"} (its bytes: the same array bit for bit back)."""
    a = np.ascontiguousarray(a)
    if a.dtype.hasobject:
        raise ValueError("pack_array: object arrays cannot be packed")
    return {
        "dtype": a.dtype.str,
        "shape": list(a.shape),
        "b64": base64.b64encode(a.tobytes()).decode("ascii"),
    }


def unpack_array(d: dict[str, Any]) -> np.ndarray:
    """`pack_array`'s output -> the array (writable)."""
    raw = base64.b64decode(d["b64"])
    return np.frombuffer(raw, dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()


def pack_instances(instances: Sequence[Instance3D]) -> list[dict[str, Any]]:
    return [
        {
            "id": int(i.id),
            "centreline": pack_array(np.asarray(i.centreline_robot)),
            "diameter_m": float(i.diameter_m),
        }
        for i in instances
    ]


def unpack_instances(items: list[dict[str, Any]]) -> list[Instance3D]:
    return [
        Instance3D(
            id=d["id"], centreline_robot=unpack_array(d["centreline"]), diameter_m=d["diameter_m"]
        )
        for d in items
    ]


def _pack_annotations(annotations: Sequence[Annotation2D]) -> list[dict[str, Any]]:
    return [
        {"id": int(a.id), "uv": pack_array(np.asarray(a.uv)), "width_px": float(a.width_px)}
        for a in annotations
    ]


def _unpack_annotations(items: list[dict[str, Any]]) -> list[Annotation2D]:
    return [
        Annotation2D(id=d["id"], uv=unpack_array(d["uv"]), width_px=d["width_px"]) for d in items
    ]


def _pack_intr(intr: Intrinsics | None) -> dict[str, Any] | None:
    return None if intr is None else intr.to_dict()


def _unpack_intr(d: dict[str, Any] | None) -> Intrinsics | None:
    return None if d is None else Intrinsics.from_dict(d)


def pack_task(task: tuple[int, str | None, dict[str, Any]]) -> dict[str, Any]:
    """A pass-1 task (image id, key to load, label_image args) -> JSON; its instances are the
    job's (all, or none: "instances" says which), packed once per chunk."""
    image_id, key, args = task
    T = args["T_robot_camera"]
    return {
        "image_id": int(image_id),
        "key": key,
        "shape": [int(x) for x in args["image_shape"]],
        "intr": _pack_intr(args["intr"]),
        "T": None if T is None else pack_array(np.asarray(T)),
        "instances": bool(args["instances"]),
        "annotations": _pack_annotations(args["annotations"]),
    }


def unpack_task(
    d: dict[str, Any], instances: list[Instance3D]
) -> tuple[int, str | None, dict[str, Any]]:
    args = dict(
        image_shape=(d["shape"][0], d["shape"][1]),
        intr=_unpack_intr(d["intr"]),
        T_robot_camera=None if d["T"] is None else unpack_array(d["T"]),
        instances=instances if d["instances"] else [],
        annotations=_unpack_annotations(d["annotations"]),
    )
    return d["image_id"], d["key"], args


def pack_view(view: tuple[int, str, Intrinsics, np.ndarray]) -> dict[str, Any]:
    image_id, key, intr, T = view
    return {"image_id": int(image_id), "key": key, "intr": intr.to_dict(), "T": pack_array(T)}


def unpack_view(d: dict[str, Any]) -> tuple[int, str, Intrinsics, np.ndarray]:
    return d["image_id"], d["key"], Intrinsics.from_dict(d["intr"]), unpack_array(d["T"])


def pack_refined(res: RefineResult, start: int, stop: int) -> dict[str, Any]:
    """What the polish of views start..stop-1 reads of a RefineResult (`refined_view_masks`):
    the refined instances, and those views' refined poses, residuals and use."""
    return {
        "instances": pack_instances(res.instances),
        "T": [pack_array(np.asarray(T)) for T in res.T_robot_camera[start:stop]],
        "rms": pack_array(np.asarray(res.per_view_rms_px)[start:stop]),
        "used": pack_array(np.asarray(res.view_used)[start:stop]),
        "fallback": res.fallback,
    }


def unpack_refined(d: dict[str, Any]) -> RefineResult:
    """`pack_refined`'s output -> a RefineResult of those views only (view k of the chunk)."""
    rms = unpack_array(d["rms"])
    return RefineResult(
        instances=unpack_instances(d["instances"]),
        T_correction=np.eye(4),
        T_camera_correction=np.eye(4),
        T_robot_camera=[unpack_array(T) for T in d["T"]],
        per_view_rms_px=rms,
        per_view_rms_px_before=rms,
        per_view_inlier_fraction=np.zeros(len(rms)),
        inlier_fraction=0.0,
        view_used=unpack_array(d["used"]),
        fallback=d["fallback"],
    )


def pack_detections(det: dict[int, list[tuple[np.ndarray, np.ndarray]]]) -> list[Any]:
    """One view's corrected lines {instance id: [(centreline_px, confidence), ...]} -> JSON."""
    return [
        [int(iid), [[pack_array(cl), pack_array(conf)] for cl, conf in lines]]
        for iid, lines in det.items()
    ]


def unpack_detections(items: list[Any]) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    return {
        iid: [(unpack_array(cl), unpack_array(conf)) for cl, conf in lines] for iid, lines in items
    }


def _plain(value: Any) -> Any:
    """json.dumps' default: NumPy scalars and arrays as Python numbers and lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")


def rows_result(per_image: dict[int, list[dict[str, Any]]]) -> list[Any]:
    """A chunk's Mask rows by image, in order, as JSON ([[image id, [row, ...]], ...]), without
    the columns the parent sets (COMMON_COLUMNS)."""
    out = [
        [image_id, [{k: v for k, v in r.items() if k not in COMMON_COLUMNS} for r in rows]]
        for image_id, rows in per_image.items()
    ]
    return json.loads(json.dumps(out, default=_plain))


def split(n: int, size: int) -> list[tuple[int, int]]:
    """[start, stop) runs of `size` over n items (the last may be shorter)."""
    return [(i, min(i + size, n)) for i in range(0, n, size)]


def fans_out(n: int, size: int) -> bool:
    """Whether a stage of n items splits into chunks of `size`: at least two chunks' worth."""
    return size > 0 and n >= 2 * size


# --- the parent's chunk rows ---------------------------------------------------------------
def _canonical(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True, default=_plain)


def stop_chunks(ctx: JobContext) -> None:
    """Cancel the chunks of a parent that failed or was cancelled (queued ones at once, running
    ones at their next progress report), while this attempt still owns the parent."""
    with ctx.runtime.session_factory.begin() as s:
        if not ctx.still_owner(s):
            log.info("label.chunks_left job_id=%s (a retry owns them)", ctx.job_id)
            return
        mine = (Job.parent_id == ctx.job_id, Job.status.in_(("queued", "running")))
        s.execute(update(Job).where(*mine).values(cancel_requested=True))
        s.execute(
            update(Job)
            .where(*mine, Job.status == "queued")
            .values(status="cancelled", finished_at=utcnow(), message="cancelled with its job")
        )


def check_parent(ctx: JobContext, parent_id: Any) -> None:
    """A chunk whose parent ended or was cancelled is cancelled (one whose parent waits to be
    retried runs: the retry adopts it)."""
    if not isinstance(parent_id, int):
        raise JobInputError("label-chunk: parent_id must be a job id")
    with ctx.runtime.session_factory() as s:
        row = s.execute(
            select(Job.status, Job.cancel_requested).where(Job.id == parent_id)
        ).one_or_none()
    if row is None or row[0] in DONE or row[1]:
        raise JobCancelled()


@dataclass
class ChunkState:
    """One chunk row as the parent sees it."""

    id: int
    index: int
    status: str
    error: str | None
    attempts: int
    worker: str | None


def _adoptable(
    earlier: list[Job], stage: str, params: list[dict[str, Any]]
) -> tuple[dict[int, int], list[int]]:
    """Of an earlier attempt's chunks of this stage: {index: id} of those with the same params
    that did not fail or get cancelled (they run on, or ran: their results stand), and the ids
    of the others still queued or running (to cancel)."""
    adopted: dict[int, int] = {}
    leftovers: list[int] = []
    for job in earlier:
        p = job.params or {}
        if p.get("stage") != stage or job.status in ("failed", "cancelled"):
            continue
        i = p.get("index")
        if isinstance(i, int) and 0 <= i < len(params) and i not in adopted:
            if _canonical(p) == _canonical(params[i]):
                adopted[i] = job.id
                continue
        if job.status != "succeeded":
            leftovers.append(job.id)
    return adopted, leftovers


class Fanout:
    """A parent label job's chunk rounds: post (or adopt) a stage's chunks, run the queued ones
    here, wait for the rest, gather their results in order. Progress counts chunks: `total`
    over the whole job, the job's progress bar moving within the stage's `band`."""

    def __init__(self, ctx: JobContext, *, total: int) -> None:
        self.ctx, self.total, self.done = ctx, total, 0
        self.states: list[ChunkState] = []  # every chunk the job has waited for, in order

    def run(
        self, stage: str, payloads: list[dict[str, Any]], band: tuple[float, float] | None
    ) -> list:
        """Each payload becomes a chunk job of this stage; returns their results, in order.
        band None: the chunks are not counted in the progress (a refinement round's)."""
        params = [
            dict(p, kind=CHUNK_KIND, parent_id=self.ctx.job_id, stage=stage, index=i)
            for i, p in enumerate(payloads)
        ]
        ids = self._post(stage, params)
        states = self._wait(stage, ids, band)
        if band is not None:
            self.done += len(ids)
        self.states += states
        with self.ctx.runtime.session_factory() as s:
            got = {
                r.id: r.result for r in s.execute(select(Job.id, Job.result).where(Job.id.in_(ids)))
            }
        return [got[i] for i in ids]

    def _post(self, stage: str, params: list[dict[str, Any]]) -> list[int]:
        """The chunk ids of this stage: those an earlier attempt of the parent made with the
        same params (not failed or cancelled) are adopted, other leftovers cancelled, the rest
        created; new ones are committed, then enqueued."""
        runtime = self.ctx.runtime
        with runtime.session_factory.begin() as s:
            self.ctx.fenced(s)  # (JobLost: a retry of the job owns its chunks now)
            parent = s.get_one(Job, self.ctx.job_id)
            earlier = s.execute(
                select(Job).where(
                    Job.parent_id == parent.id,
                    Job.kind == CHUNK_KIND,
                    Job.params["stage"].as_string() == stage,
                )
            ).scalars()
            adopted, leftovers = _adoptable(list(earlier), stage, params)
            if leftovers:
                s.execute(update(Job).where(Job.id.in_(leftovers)).values(cancel_requested=True))
                s.execute(
                    update(Job)
                    .where(Job.id.in_(leftovers), Job.status == "queued")
                    .values(status="cancelled", finished_at=utcnow(), message="superseded")
                )
            new = {
                i: Job(
                    kind=CHUNK_KIND,
                    project_id=parent.project_id,
                    created_by=parent.created_by,
                    parent_id=parent.id,
                    status="queued",
                    params=p,
                    max_attempts=runtime.settings.job_max_attempts,
                    message=f"chunk {i + 1}/{len(params)} of the {stage} stage",
                )
                for i, p in enumerate(params)
                if i not in adopted
            }
            s.add_all(new.values())
            s.flush()
            ids = [adopted[i] if i in adopted else new[i].id for i in range(len(params))]
        if adopted:
            log.info("label.chunks_adopted job_id=%s stage=%s n=%s", parent.id, stage, len(adopted))
        for i in sorted(new):  # (one the broker does not take: the parent or the reaper sends it)
            runtime.send(ids[i])
        return ids

    def _states(self, ids: list[int]) -> list[ChunkState]:
        with self.ctx.runtime.session_factory() as s:
            rows = {
                r.id: r
                for r in s.execute(
                    select(Job.id, Job.status, Job.error, Job.attempts, Job.worker).where(
                        Job.id.in_(ids)
                    )
                )
            }
        return [
            ChunkState(i, k, rows[i].status, rows[i].error, rows[i].attempts, rows[i].worker)
            for k, i in enumerate(ids)
        ]

    def _wait(
        self, stage: str, ids: list[int], band: tuple[float, float] | None
    ) -> list[ChunkState]:
        """Until every chunk succeeded: run a queued one here (the runner's claim: another
        worker may win it), or wait; JobCancelled when the parent is cancelled, ChunkFailed
        naming the first chunk that failed for good (or was cancelled alone)."""
        n = len(ids)
        while True:
            states = self._states(ids)
            ok = sum(st.status == "succeeded" for st in states)
            # (both raise JobCancelled when the parent was cancelled)
            if band is None:
                self.ctx.check_cancelled()
            else:
                lo, hi = band
                self.ctx.progress(lo + (hi - lo) * ok / n, f"chunk {self.done + ok}/{self.total}")
            if ok == n:
                return states
            for st in states:
                if st.status in ("failed", "cancelled"):
                    why = st.error or st.status
                    raise ChunkFailed(f"chunk {st.index + 1}/{n} of the {stage} stage: {why}")
            queued = [st.id for st in states if st.status == "queued"]
            if queued:
                self.ctx.runtime.run_job_task.call_local(queued[0])
            else:
                time.sleep(POLL_S)

    def summary(self, size: int) -> dict[str, Any]:
        """The parent's result "chunks": how many, who ran them, which retried."""
        return {
            "images_per_chunk": size,
            "count": len(self.states),
            "counted": self.total,
            "workers": sorted({st.worker for st in self.states if st.worker}),
            "retried": [st.id for st in self.states if st.attempts > 1],
        }


class ChunkedDetections:
    """`correct_and_refine`'s `processes` for a job that fans out: each refinement round's CNN
    views corrected in chunk jobs (at most `chunks` a round), the same detections, in order, as
    its own threads or processes give. The views' loaders give their storage keys (the chunks
    load the images), so no image is decoded here."""

    def __init__(self, fan: Fanout, corrector: Any, base: dict[str, Any], *, chunks: int) -> None:
        self.fan, self.corrector, self.base, self.chunks = fan, corrector, base, chunks
        self.rounds = 0

    def serves(self, corrector: Any) -> bool:
        return corrector is self.corrector

    def detections(self, items: Any) -> Iterator[dict]:
        """items: (key or None, intr, T_robot_camera, instances, single) per view."""
        return self._detections(list(items))

    def _detections(self, items: list[Any]) -> Generator[dict, None, None]:
        self.rounds += 1
        seen = [k for k, item in enumerate(items) if item[0] is not None]
        dets: list[dict] = [{} for _ in items]
        if seen:
            size = -(-len(seen) // self.chunks)
            runs = [seen[a:b] for a, b in split(len(seen), size)]
            _, _, _, insts, single = items[seen[0]]
            payloads = [
                dict(
                    self.base,
                    instances=pack_instances(insts),
                    single=bool(single),
                    views=[
                        {
                            "key": items[k][0],
                            "intr": items[k][1].to_dict(),
                            "T": pack_array(items[k][2]),
                        }
                        for k in run
                    ],
                )
                for run in runs
            ]
            results = self.fan.run(f"refine-{self.rounds}", payloads, band=None)
            weights = getattr(self.corrector, "weights_sha256", None)
            for run, result in zip(runs, results, strict=True):
                if result.get("weights_sha256") != weights:
                    raise ChunkFailed(
                        f"a refinement chunk ran the corrector weights "
                        f"{result.get('weights_sha256')}, this job {weights}: every worker must "
                        "load the same weights"
                    )
                for k, det in zip(run, result["detections"], strict=True):
                    dets[k] = unpack_detections(det)
        yield from dets
