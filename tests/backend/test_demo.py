"""The demo seed: visible only when complete, cleared and redone after a seed killed midway;
its planning session in its project."""

from __future__ import annotations

from sqlalchemy import func, select


def test_seed_demo_replaces_a_half_built_demo_and_runs_once(tmp_path):
    from backend.demo import DEMO_NAME, SEED_PRINCIPAL, SEEDING_NAME, seed_demo
    from backend.migrate import upgrade
    from backend.orm import GroundTruthMask, Image, Instance, Job, PlanningSession, Project
    from backend.runtime import build_runtime
    from backend.services import projects
    from backend.settings import Settings

    settings = Settings(data_dir=tmp_path, admin_token="t", queue_name="demo-test")
    runtime = build_runtime(settings)
    upgrade(settings, engine=runtime.engine)
    with runtime.session_factory() as s:  # what a seed killed after its first commit leaves
        projects.create_project(s, SEED_PRINCIPAL, name=SEEDING_NAME, categories=["cable"])

    project_id = seed_demo(settings, n_views=2)
    assert project_id is not None
    with runtime.session_factory() as s:
        names = s.execute(select(Project.name)).scalars().all()
        assert names == [DEMO_NAME]

        def count(model):
            return s.scalar(
                select(func.count()).select_from(model).where(model.project_id == project_id)
            )

        assert count(Image) == 2
        assert count(Instance) == 3
        assert count(Job) == 1
        assert count(PlanningSession) == 1  # the demo session is the demo project's
        assert count(GroundTruthMask) == 6  # the scene's masks: 3 cables in each of 2 views
    assert seed_demo(settings, n_views=2) is None
