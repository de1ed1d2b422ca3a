"""Study progress: every job counted once, also when a grid trains one method and seed at several settings."""

from __future__ import annotations

from study.plan import OnlineProtocol, TrainJob
from study.progress import StudyProgress


def _job(method: str, seed: int, sets: tuple[str, ...] = ()) -> TrainJob:
    return TrainJob(method, seed, ("A", "B"), "cpu", 2, sets, OnlineProtocol(episodes_per_scene=0))


def test_grid_jobs_have_their_own_labels_and_are_each_counted() -> None:
    jobs = [_job("ewc", 0, ("method.ewc_lambda=1e6",)), _job("ewc", 0, ("method.ewc_lambda=1e8",)), _job("ewc", 0)]
    assert [j.label for j in jobs] == ["ewc[ewc_lambda=1e6]/seed0", "ewc[ewc_lambda=1e8]/seed0", "ewc/seed0"]
    assert _job("hyp", 1, ("train.eval_cases=24",)).label == "hyp/seed1", "train settings are shared by a whole study"
    lines: list[str] = []
    progress = StudyProgress(jobs, lines.append)
    progress.handle(("epoch", jobs[0].label, 0, 1, 2, 1))
    progress.job_done(jobs[0].label, "trained")
    progress.job_done(jobs[1].label, "already trained (cached)", trained=False)
    assert progress.status_line().startswith("[2/3 runs done"), progress.status_line()
    assert progress.total_units == jobs[0].units() + jobs[2].units()


def test_a_rerun_over_trained_runs_shows_a_closed_loop_eta() -> None:
    """Training cached, closed loop to do: the ETA is the unfinished online jobs x the mean evaluation / workers."""
    jobs = [TrainJob("hyp", s, ("A", "B"), "cpu", 2, (), OnlineProtocol(episodes_per_scene=8)) for s in range(5)]
    jobs.append(_job("hyp", 9))  # no closed loop: never counted
    progress = StudyProgress(jobs, [].append, workers=2)
    assert progress.eta() == "training ETA: measuring"
    progress.job_done(jobs[0].label, "cached", trained=False, online_seconds=0.0)  # its online results were cached too
    assert "closed loop" not in progress.eta()
    progress.job_done(jobs[1].label, "cached", trained=False, online_seconds=40.0)
    progress.job_done(jobs[2].label, "cached", trained=False, online_seconds=60.0)
    # 2 online jobs left (seeds 3, 4), 50 s each, 2 workers: 50 s
    assert progress.eta() == "training ETA: measuring, closed loop ~50s (2 to evaluate)"
    progress.job_done(jobs[5].label, "cached", trained=False)
    assert progress.eta().endswith("(2 to evaluate)")


def test_while_runs_train_the_training_eta_alone_covers_the_evaluations() -> None:
    """Its rate is measured over wall time that includes the evaluations: a second ETA would count them twice."""
    jobs = [TrainJob("hyp", s, ("A", "B"), "cpu", 2, (), OnlineProtocol(episodes_per_scene=8)) for s in range(3)]
    progress = StudyProgress(jobs, [].append, workers=1)
    progress.handle(("epoch", jobs[0].label, 0, 1, 2, 1))
    progress.job_done(jobs[0].label, "trained", online_seconds=30.0)
    assert progress.eta().startswith("training ETA ~") and "closed loop" not in progress.eta()
    for j in jobs[1:]:  # the other two finish training; seed 2's evaluation is still running
        progress.handle(("epoch", j.label, 1, 2, 2, 4))
    progress.job_done(jobs[1].label, "trained", online_seconds=50.0)
    assert progress.eta().endswith("closed loop ~40s (1 to evaluate)"), progress.eta()


def test_a_resumed_run_counts_only_the_epochs_left_and_a_failed_one_is_not_done() -> None:
    """A rerun after an interruption: the epochs trained before it are neither work left nor work measured."""
    jobs = [_job("none", 0), _job("joint", 0), _job("hyp", 0)]
    progress = StudyProgress(jobs, [].append)
    full = sum(j.units() for j in jobs)
    epochs = jobs[0].epochs_per_scene or 0
    # none resumes in stage 2 (its first epoch here is the last one); joint resumes 1 epoch into stage 2
    progress.handle(("epoch", jobs[0].label, 1, epochs, epochs, 1))
    progress.handle(("epoch", jobs[1].label, 1, 2, epochs, 2))
    behind = jobs[0].units_before(1, epochs - 1) + jobs[1].units_before(1, 1)
    assert behind == (epochs + epochs - 1) + (epochs + 2)  # joint's stage 2 trains on both scenes
    assert progress.total_units == full - behind
    progress.job_done(jobs[0].label, "trained")
    assert progress.done_units[jobs[0].label] == jobs[0].units() - jobs[0].units_before(1, epochs - 1)
    progress.job_done(jobs[2].label, "FAILED: its process was killed by SIGKILL", trained=False, failed=True)
    assert progress.status_line().startswith(f"[1/{len(jobs)} runs done, 1 failed"), progress.status_line()


def test_once_a_job_has_finished_the_eta_counts_what_whole_jobs_took(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """joint first, 30 s of start-up before its first epoch: the rate of scene-epochs since then left those
    seconds (and each run's evaluations) out, and the ETA came out short."""
    import time

    clock = [0.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    jobs = [_job("joint", 0), _job("hyp", 0), _job("none", 0)]  # joint 3 units a scene-epoch count, the others 2
    progress = StudyProgress(jobs, [].append, workers=1)
    progress.handle(("start", jobs[0].label, "joint-run"))
    clock[0] = 30.0
    progress.handle(("epoch", jobs[0].label, 0, 1, 2, 1))
    clock[0] = 100.0
    progress.job_done(jobs[0].label, "trained")
    # hyp and none, each 2/3 of joint's units: 2 x 100 x 2/3 = 133 s (the epoch rate said 4 units x 70 s / 6 = 47 s)
    assert progress.eta() == "training ETA ~2m13s", progress.eta()
    progress.handle(("start", jobs[1].label, "hyp-run"))
    clock[0] = 130.0  # hyp is 30 s in: 67 - 30 + 67 s left
    assert progress.eta() == "training ETA ~1m43s", progress.eta()
    clock[0] = 170.0
    progress.job_done(jobs[1].label, "trained")
    assert progress.eta() == "training ETA ~1m10s", progress.eta()  # none: as long as hyp, its size, took
    two = StudyProgress(jobs, [].append, workers=2)
    two.handle(("start", jobs[0].label, "joint-run"))
    clock[0] = 270.0
    two.job_done(jobs[0].label, "trained")
    assert two.eta() == "training ETA ~1m07s", two.eta()  # two jobs of 67 s on two workers: one job's time
