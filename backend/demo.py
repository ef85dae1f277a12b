"""The demo project `make run` seeds so a new user sees images, instances and masks at once
(and can score them: the scene's own masks are its ground truth)."""

from __future__ import annotations

import logging

import numpy as np
from sqlalchemy import select

from backend.auth import Principal
from backend.orm import PlanningSession, Project
from backend.runtime import build_runtime
from backend.settings import Settings

log = logging.getLogger("dlolab.demo")
DEMO_NAME = "demo: synthetic cables"
# The demo is built under this name and renamed once complete, so nobody sees half of it and a
# seed killed midway is cleared and redone on the next start.
SEEDING_NAME = "(seeding) demo: synthetic cables"
SEED_PRINCIPAL = Principal(user_id=None, name="demo-seed", role="admin")


def create_scene_project(s, settings: Settings, scene, *, name: str, description: str = "") -> int:
    """A project holding a synthetic scene as a labeller would: camera, calibration, posed images
    and the pen's 3D instances (in the tracker frame)."""
    from backend.schemas_labeling import CalibrationSet, CameraCreate, ImageMeta, InstanceCreate
    from backend.services import calibration, cameras, images, instances, projects

    project = projects.create_project(
        s, SEED_PRINCIPAL, name=name, categories=["cable"], description=description
    )
    intr = scene.intrinsics
    camera = cameras.create_camera(
        s,
        SEED_PRINCIPAL,
        project_id=project.id,
        body=CameraCreate(name="eye-in-hand", **intr.to_dict()),
    )
    calibration.set_calibration(
        s,
        SEED_PRINCIPAL,
        project_id=project.id,
        body=CalibrationSet(
            T_robot_tracker=scene.T_robot_tracker_believed.tolist(),
            T_flange_camera=scene.T_flange_camera_believed.tolist(),
            table_z=scene.table_z,
        ),
    )
    for i in range(scene.n_views):
        images.add_image(
            s,
            SEED_PRINCIPAL,
            project_id=project.id,
            data=scene.image_png(i),
            file_name=f"view_{i:02d}.png",
            meta=ImageMeta(camera_id=camera.id, T_robot_flange=scene.T_robot_flange(i).tolist()),
            images_dir=settings.images_dir,
            max_pixels=settings.max_image_pixels,
        )
    for dlo in scene.dlos:
        instances.create_instance(
            s,
            SEED_PRINCIPAL,
            project_id=project.id,
            body=InstanceCreate(
                category="cable",
                diameter=dlo.diameter_m,
                frame="tracker",
                points=dlo.keypoints_tracker.tolist(),
            ),
        )
    return project.id


def seed_demo(settings: Settings, *, n_views: int = 8, seed: int = 7) -> int | None:
    """Create the demo project and planning session once; returns the project id when created."""
    from backend.services import jobs, projects
    from workers.synth.scene import make_scene

    runtime = build_runtime(settings)
    with runtime.session_factory() as s:
        if s.execute(select(Project.id).where(Project.name == DEMO_NAME)).first():
            log.info("demo.exists")
            return None
        for leftover in s.execute(select(Project.id).where(Project.name == SEEDING_NAME)).scalars():
            log.info("demo.clear_partial project_id=%s", leftover)
            projects.delete_project(
                s, SEED_PRINCIPAL, project_id=leftover, images_dir=settings.images_dir
            )
        scene = make_scene(
            seed,
            n_dlos=3,
            n_views=n_views,
            diameter_range=(0.005, 0.010),
            operator_error_m=0.002,
            calib_error=(0.5, 0.003),
        )
        project_id = create_scene_project(
            s,
            settings,
            scene,
            name=SEEDING_NAME,
            description=f"A synthetic scene: 3 cables seen from {n_views} eye-in-hand views, "
            "labelled once with the tracker pen.",
        )
        _seed_ground_truth(s, project_id, scene)
        projects.update_project(
            s, SEED_PRINCIPAL, project_id=project_id, changes={"name": DEMO_NAME}
        )
        job = jobs.submit_job(
            s,
            runtime,
            kind="label",
            project_id=project_id,
            created_by=None,
            params={"kind": "label", "correction": "cnn", "image_ids": None, "refine": True},
        )
        _seed_planning(s, runtime, project_id)
        log.info("demo.created project_id=%s label_job=%s", project_id, job.id)
        return project_id


def _seed_ground_truth(s, project_id: int, scene) -> None:
    """The scene's own visible masks as the project's ground truth (a COCO dict, as a user
    uploads one), so that the evaluation page scores the label job's masks at once."""
    from backend.services import evaluation
    from workers.labeling.coco import encode_rle

    images: list[dict] = []
    annotations: list[dict] = []
    H, W = scene.intrinsics.height, scene.intrinsics.width
    for i in range(scene.n_views):
        images.append({"id": i + 1, "file_name": f"view_{i:02d}.png", "width": W, "height": H})
        for mask in scene.gt_masks(i):
            if mask.any():
                annotations.append(
                    {
                        "id": len(annotations) + 1,
                        "image_id": i + 1,
                        "category_id": 1,
                        "segmentation": encode_rle(mask),
                    }
                )
    coco = {
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "cable"}],
    }
    evaluation.import_ground_truth(s, SEED_PRINCIPAL, project_id=project_id, coco=coco)


def _seed_planning(s, runtime, project_id: int) -> None:
    """A planning session toward a U with its first observation, ready to step through, in the
    demo project (its members see it)."""
    from backend.services import planning

    if s.execute(select(PlanningSession.id).where(PlanningSession.name == "demo: U")).first():
        return
    row = planning.create_session(
        s,
        SEED_PRINCIPAL,
        runtime,
        body={
            "name": "demo: U",
            "project_id": project_id,
            "length": 0.30,
            "mass": 0.05,
            "kd": 15.0,
            "kb": 0.75,
            "target": "U",
            "target_centre": [0.45, 0.0],
            "horizon": 1,
        },
    )
    straight = np.stack([np.linspace(0.30, 0.60, 16), np.zeros(16)], 1)
    planning.post_observation(
        s,
        SEED_PRINCIPAL,
        runtime,
        session_id=row.id,
        body={"shape": straight.tolist(), "plan": True},
    )
    log.info("demo.planning session_id=%s", row.id)
