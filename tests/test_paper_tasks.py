"""The campaign queue's pieces: batch commands parse to the paper's protocol, a batch's state and
progress are read right from its files, and the pinned launcher runs every job and reports failures."""

import importlib.util
import json
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from stac_brax import run_io
from stac_brax.cli import build_parser

REPO = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


paper_tasks = _load("paper_tasks")
pinned = _load("pinned")


def _write_seed(directory, seed, returns, steps_per_eval=1000, seconds_per_eval=100.0):
    rows = [{"env_steps": (i + 1) * steps_per_eval, "eval_return": r, "train_seconds": (i + 1) * seconds_per_eval}
            for i, r in enumerate(returns)]
    (directory / f"seed{seed}").mkdir(parents=True, exist_ok=True)
    run_io.write_metrics_csv(directory / f"seed{seed}" / "metrics.csv", rows)


def test_batch_commands_parse_to_five_seeds_at_the_task_budget(tmp_path):
    import dataclasses

    from stac_brax.config import Config, validate

    names = [t.name for t in paper_tasks.TASKS]
    assert names[:2] == ["hopper", "walker2d"] and len(set(names)) == len(names)
    every_batch = sum(paper_tasks.STUDIES.values(), ())
    for batch in every_batch:
        d, task = batch.run_dir(tmp_path), batch.task
        args = build_parser().parse_args([str(c) for c in batch.command(d)[2:]])
        assert (args.env, args.algo, args.seeds, args.num_envs) == (task.env, batch.algo, 5, 16)
        assert args.total_steps == args.buffer_size == task.total_steps
        assert args.out == str(d)
        fields = {f.name for f in dataclasses.fields(Config)}
        given = {k: v for k, v in vars(args).items() if k in fields}
        given["sweep"] = tuple(given["sweep"] or ())  # as train.py builds it
        validate(Config(**given).resolved(action_size=6))
        if batch in paper_tasks.BETA_DOWN_STUDY:
            assert (args.beta, args.beta_auto_down) == ("auto", 0.25)
    dirs = {b.run_dir(tmp_path).name for b in every_batch}
    # campaign 8 tasks x 2, baselines 3 x 2, beta 3 x 2, beta_auto 5, bandit 3, beta_down 3
    assert len(dirs) == 39 and {"BipedalWalkerHardcore-v3-sac-300k", "walker2d-tqc-300k", "hopper-droq-300k",
                                "ant-stac-beta_auto-300k"} <= dirs
    assert {b.algo for b in paper_tasks.BASELINES} == {"tqc", "topsac", "droq"}
    assert len(dirs) == 39 and "hopper-stac-beta_auto_down0.25-300k" in dirs and "walker2d-stac-300k" in dirs and "hopper-stac-beta_auto-300k" in dirs
    assert "InvertedDoublePendulum-v4-stac-beta_bandit-50k" in dirs
    assert {b.algo for b in paper_tasks.BETA_STUDY + paper_tasks.BANDIT_STUDY + paper_tasks.BETA_DOWN_STUDY} == {"stac"}
    walker = paper_tasks.CAMPAIGN[3]
    d = walker.run_dir(tmp_path)
    d.mkdir()
    (d / run_io.RESUME_FILE).write_bytes(b"")
    assert [str(c) for c in walker.command(d)[2:]] == ["--resume", str(d), "--no_progress"]
    assert [str(c) for c in walker.command(d, workers=2)[2:]] == ["--resume", str(d), "--no_progress"]
    d = paper_tasks.CAMPAIGN[2].run_dir(tmp_path)
    args = build_parser().parse_args([str(c) for c in paper_tasks.CAMPAIGN[2].command(d, workers=2)[2:]])
    assert (args.workers, args.seeds, args.out) == ("2", 5, str(d))
    d.mkdir()
    (d / f"worker1.{run_io.RESUME_FILE}").write_bytes(b"")  # a --workers batch resumes with its own split
    assert paper_tasks.state(d) == "resumable"
    assert [str(c) for c in paper_tasks.CAMPAIGN[2].command(d, workers=2)[2:]] == ["--resume", str(d), "--no_progress"]


def test_state_and_progress_read_the_batch_files(tmp_path):
    d = tmp_path / "walker2d-stac-300k"
    assert paper_tasks.state(d) == "new" and paper_tasks.progress(d) is None
    _write_seed(d, 0, [10, 20, 30])
    _write_seed(d, 1, [30, 40])  # the least advanced seed sets the common evaluation
    assert paper_tasks.state(d) == "started"
    p = paper_tasks.progress(d)
    assert p["seeds"] == 2 and p["transitions"] == 2000 and p["most"] == 3000
    assert p["last"] == (30.0, 10.0) and p["average"] == (25.0, 10.0)
    assert p["rate"] == 10.0 and p["lead_rate"] == 10.0 and p["trained"] == 5000
    (d / run_io.RESUME_FILE).write_bytes(b"")
    assert paper_tasks.state(d) == "resumable"
    # a live process other than this one (this process's parent) writes it
    (d / run_io.LOCK_FILE).write_text(f"{os.getppid()}@{socket.gethostname()}\n")
    assert paper_tasks.state(d) == "running"
    assert paper_tasks.writers_here(tmp_path) == [os.getppid()]  # the overlapped queue counts its cores
    (d / run_io.LOCK_FILE).unlink()
    assert paper_tasks.writers_here(tmp_path) == []
    (d / "summary.json").write_text("{}")
    assert paper_tasks.state(d) == "done"
    table = paper_tasks.status_table(paper_tasks.CAMPAIGN[2:4], tmp_path)
    assert "| walker2d-stac-300k | done | 2 | 2,000 (up to 3,000) of 300,000 | 30.0 +- 10.0 | 25.0 +- 10.0 | 10.0 | 0.0 |" in table
    assert "| walker2d-sac-300k | new | 0 | 0 of 300,000 | - | - | - | - |" in table
    (d / "summary.json").unlink()  # 5 seeds x 300,000 less the 5,000 trained, at 10 transitions/s
    table = paper_tasks.status_table(paper_tasks.CAMPAIGN[2:4], tmp_path)
    assert f"| 10.0 | {(5 * 300_000 - 5_000) / 10 / 3600:.1f} |" in table
    assert "Seed-hours left in the batches with a rate: 41.5" in table and "1 batches (walker2d-sac-300k)" in table


def test_the_pinned_launcher_runs_every_job_and_returns_exit_codes(tmp_path):
    jobs = [([sys.executable, "-c", f"import os, sys; print(os.environ['XLA_FLAGS']); sys.exit({code})"],
             tmp_path / f"job{i}.log") for i, code in enumerate([0, 3, 0])]
    codes = pinned.launch_all(jobs, pinned.usable_cores()[:1], nice=5, poll_seconds=0.05)
    assert codes == {str(tmp_path / "job0.log"): 0, str(tmp_path / "job1.log"): 3, str(tmp_path / "job2.log"): 0}
    assert (tmp_path / "job2.log").read_text().strip() == pinned.SINGLE_THREAD
    # a slot of several cores, as paper_tasks --workers gives a batch
    cores = ",".join(map(str, pinned.usable_cores()))
    job = [sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"]
    assert pinned.launch_all([(job, tmp_path / "both.log")], [cores], nice=5, poll_seconds=0.05) == {
        str(tmp_path / "both.log"): 0}
    assert (tmp_path / "both.log").read_text().strip() == str(pinned.usable_cores())
    # more jobs at once than cores (paper_tasks --per_seed --jobs 3): all run together, each pinned
    # to one core at a time, and moved round the cores
    cores = pinned.usable_cores()[:2]
    script = ("import os, sys, time; end = time.time() + 1.5; f = open(sys.argv[1], 'w')\n"
              "while time.time() < end: f.write(f'{time.time()} {sorted(os.sched_getaffinity(0))}' + chr(10)); "
              "f.flush(); time.sleep(0.02)")
    jobs = [([sys.executable, "-c", script, tmp_path / f"shared{i}"], tmp_path / f"shared{i}.log") for i in range(3)]
    assert set(pinned.launch_all(jobs, cores, nice=5, poll_seconds=0.05, at_once=3,
                                 rotate_seconds=0.2).values()) == {0}
    samples = [[line.split(" ", 1) for line in (tmp_path / f"shared{i}").read_text().splitlines()] for i in range(3)]
    assert max(float(s[0][0]) for s in samples) < min(float(s[-1][0]) for s in samples)  # together
    for job in samples:
        seen = {affinity for _, affinity in job}
        assert all(len(json.loads(a)) == 1 for a in seen), seen  # one core at a time
        assert len(seen) == len(cores), seen  # and every core in turn


# A stand-in for train.py --workers: runs a short-lived Python child first (as mujoco's glfw
# probe does), then starts one worker per duration, each logging its core, scheduling policy
# and nice value until it ends, and waits for them.
FAKE_WORKER = f"""# stands in for {pinned.WORKER_MODULE}
import json, os, sys, time
end = time.time() + float(sys.argv[2])
with open(sys.argv[1], "a") as f:
    while time.time() < end:
        f.write(json.dumps([time.time(), sorted(os.sched_getaffinity(0)), os.sched_getscheduler(0),
                            os.getpriority(os.PRIO_PROCESS, 0)]) + chr(10))
        f.flush()
        time.sleep(0.02)
"""
FAKE_BATCH = f"""
import subprocess, sys
subprocess.run([sys.executable, "-c", "import time; time.sleep(0.5)"])
out, durations = sys.argv[1], sys.argv[2:]
children = [subprocess.Popen([sys.executable, "-c", {FAKE_WORKER!r}, f"{{out}}.worker{{i}}", d])
            for i, d in enumerate(durations)]
sys.exit(max(c.wait() for c in children))
"""


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _two_cores():
    import pytest

    cores = pinned.usable_cores()[:2]
    if len(cores) < 2:
        pytest.skip("needs two cores")
    return cores


def test_the_overlapped_launcher_starts_the_next_batch_on_the_core_a_worker_frees(tmp_path):
    cores = _two_cores()
    script = tmp_path / "fake_batch.py"
    script.write_text(FAKE_BATCH)
    # Batch a: a long worker and a short one (seeds 3 + 2); b starts when a's short one ends.
    jobs = [([sys.executable, script, tmp_path / "a", "6", "1.5"], tmp_path / "a.log"),
            ([sys.executable, script, tmp_path / "b", "6", "6"], tmp_path / "b.log")]
    codes = pinned.launch_overlapped(jobs, cores, nice=7, poll_seconds=0.05)
    assert codes == {str(tmp_path / "a.log"): 0, str(tmp_path / "b.log"): 0}
    a0, a1, b0, b1 = (_records(tmp_path / name) for name in ("a.worker0", "a.worker1", "b.worker0", "b.worker1"))
    a_ends = a0[-1][0]
    assert a1[-1][0] < b0[0][0] < a_ends  # b started once a's short worker ended
    assert a0[-1][1] == [cores[0]] and a1[-1][1] == [cores[1]] and a0[-1][3] == 7
    assert b0[-1][1] == [cores[1]]  # b's first worker on the core a freed, at nice 7 throughout
    assert all(r[2] == os.SCHED_OTHER and r[3] == 7 for r in b0)
    # b's second worker on a's busy core: SCHED_IDLE while a's worker runs there (where this
    # process may take it back), then at nice 7
    while_a = [r for r in b1 if b1[0][0] + 1.5 < r[0] < a_ends - 0.3]
    after_a = [r for r in b1 if r[0] > a_ends + 0.5]
    idle = os.SCHED_IDLE if pinned.can_yield(7) else os.SCHED_OTHER
    assert while_a and all(r[1] == [cores[0]] and r[2] == idle for r in while_a)
    assert after_a and all(r[1] == [cores[0]] and r[2] == os.SCHED_OTHER and r[3] == 7 for r in after_a)


def test_the_overlapped_launcher_counts_a_batch_started_elsewhere(tmp_path):
    import subprocess

    cores = _two_cores()
    script = tmp_path / "fake_batch.py"
    script.write_text(FAKE_BATCH)
    # A batch another command started, one worker left, pinned to the second core.
    other = subprocess.Popen(["taskset", "-c", str(cores[1]), sys.executable, script, tmp_path / "x", "6"])
    try:
        while not (tmp_path / "x.worker0").exists():
            time.sleep(0.01)
        job = ([sys.executable, script, tmp_path / "b", "3.5", "5"], tmp_path / "b.log")
        assert pinned.launch_overlapped([job], cores, nice=7, running_elsewhere=(other.pid,),
                                        poll_seconds=0.05) == {str(tmp_path / "b.log"): 0}
    finally:
        other.wait()
    x, b0, b1 = (_records(tmp_path / name) for name in ("x.worker0", "b.worker0", "b.worker1"))
    assert b0[-1][1] == [cores[0]] and b0[-1][0] < x[-1][0] - 1.0
    # b's second worker behind the other batch's, until b's first ends and frees the first core
    idle = os.SCHED_IDLE if pinned.can_yield(7) else os.SCHED_OTHER
    behind = [r for r in b1 if b1[0][0] + 1.5 < r[0] < b0[-1][0] - 0.3]
    moved = [r for r in b1 if r[0] > b0[-1][0] + 0.5]
    assert behind and all(r[1] == [cores[1]] and r[2] == idle for r in behind)
    assert moved and all(r[1] == [cores[0]] and r[2] == os.SCHED_OTHER and r[3] == 7 for r in moved)
    assert all(r[1] == [cores[1]] and r[2] == os.SCHED_OTHER for r in x)  # the other command's batch as it was


def test_the_import_check_finds_a_checkout_whose_trainer_does_not_import(tmp_path):
    assert pinned.trainer_import_error(paper_tasks.ROOT) is None
    # What an install pointing at a removed checkout gives: train.py's own stac_brax is
    # found, but a subpackage it imports from the install is not.
    (tmp_path / "stac_brax").mkdir()
    (tmp_path / "stac_brax" / "__init__.py").write_text("")
    (tmp_path / "stac_brax" / "runner.py").write_text("from stac_brax import not_installed_here\n")
    why = pinned.trainer_import_error(tmp_path)
    assert why.startswith(f"train.py cannot import the trainer from {tmp_path}: ImportError")
    assert "not_installed_here" in why and f"pip install -e {tmp_path}" in why


def _finished_seed(batch_dir, seed, total_steps=300_000):
    """A seed trained as its own process: config.json, metrics.csv and summary.json, as train.py --seed writes them."""
    from stac_brax.config import Config

    d = batch_dir / f"seed{seed}"
    _write_seed(batch_dir, seed, [100.0 + seed, 200.0 + seed], steps_per_eval=total_steps // 2)
    cfg = Config(env="hopper", algo="stac", seed=seed, total_steps=total_steps, out=str(d)).resolved(action_size=3)
    run_io.write_json(d / "config.json", cfg.to_dict())
    run_io.write_json(d / "summary.json", {"label": f"seed{seed}", "seed": seed, "env_steps": total_steps,
                                           "final_eval_return": 200.0 + seed, "compile_seconds": 1.0 + seed,
                                           "train_seconds": 10.0 * (seed + 1), "eval_seconds": 2.0})


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_per_seed_jobs_train_only_the_seeds_left_and_finish_the_batch(tmp_path, monkeypatch):
    batch = paper_tasks.CAMPAIGN[0]  # hopper STAC
    d = batch.run_dir(tmp_path / "runs")
    logs = tmp_path / "logs"
    # seed 0 finished, seed 1 has a resume state, seed 2 is another live process's, seeds 3-4 are stale
    _finished_seed(d, 0)
    (d / "seed1").mkdir(parents=True)
    (d / "seed1" / run_io.RESUME_FILE).write_bytes(b"")
    (d / "seed2").mkdir()
    (d / "seed2" / run_io.LOCK_FILE).write_text(f"{os.getppid()}@{socket.gethostname()}\n")
    _write_seed(d, 3, [5.0])
    assert [paper_tasks.seed_state(d, s, 300_000) for s in range(5)] == ["done", "resumable", "running", "todo", "todo"]
    run_io.write_json(d / "seed3" / "summary.json", {"label": "seed3", "env_steps": 1000, "diverged": "step 1000"})
    assert paper_tasks.seed_state(d, 3, 300_000) == "done"  # rerunning a diverged seed diverges alike
    (d / "seed3" / "summary.json").unlink()
    run_io.write_json(d / "seed3" / "summary.json", {"label": "seed3", "env_steps": 1000})
    assert paper_tasks.seed_state(d, 3, 300_000) == "todo"  # a shorter budget's
    (d / "seed3" / "summary.json").unlink()
    assert paper_tasks.state(d) == "running"
    (d / "seed2" / run_io.LOCK_FILE).unlink()
    assert paper_tasks.state(d) == "seeds"  # never restarted whole: that would delete seed 0

    jobs = paper_tasks.per_seed_jobs(batch, tmp_path / "runs", logs)
    assert [log.name for _, log in jobs] == [f"hopper-stac-300k-seed{s}.log" for s in (1, 2, 3, 4)]
    assert [str(c) for c in jobs[0][0][2:]] == ["--resume", str(d / "seed1"), "--no_progress"]
    args = build_parser().parse_args([str(c) for c in jobs[1][0][2:]])
    assert (args.env, args.algo, args.seed, args.seeds, args.out) == ("hopper", "stac", 2, 1, str(d / "seed2"))
    assert (args.total_steps, args.buffer_size, args.num_envs, args.eval_every, args.overwrite) == (300_000, 300_000, 16, 5000, True)
    # a batch-wide resume state or lock belongs to one process: no seed is split off it
    (d / run_io.RESUME_FILE).write_bytes(b"")
    assert paper_tasks.per_seed_jobs(batch, tmp_path / "runs", logs) == []
    (d / run_io.RESUME_FILE).unlink()

    # The queue: each seed's process (a stand-in that writes what train.py --seed writes) ends,
    # and the batch is finished after the last one.
    script = ("import sys; sys.path.insert(0, {tests!r}); from pathlib import Path; import test_paper_tasks as t; "
              "t._finished_seed(Path({d!r}), {seed})")

    def seed_command(self, directory, seed):
        return [sys.executable, "-c", script.format(tests=str(REPO / "tests"), d=str(directory), seed=seed)]

    monkeypatch.setattr(paper_tasks.Batch, "seed_command", seed_command)
    monkeypatch.setattr(paper_tasks, "trainer_import_error", lambda root: None)
    assert not (d / "summary.json").exists()
    code = paper_tasks.per_seed([batch, paper_tasks.CAMPAIGN[1]], tmp_path / "runs", logs,
                                pinned.usable_cores()[:1], nice=5, poll_seconds=0.05)
    summary = json.loads((d / "summary.json").read_text())
    assert code == 0 and paper_tasks.state(d) == "done"
    assert [s["label"] for s in summary["per_run"]] == [f"seed{s}" for s in range(5)]
    assert summary["runs"] == summary["workers"] == 5 and "env_steps_per_second" not in summary
    assert summary["train_seconds"] == 50.0 and summary["diverged"] == []
    config = run_io.load_config(d)
    assert (config.seed, config.seeds, config.out, config.env, config.total_steps) == (0, 5, str(d), "hopper", 300_000)
    assert (d / "learning_curves.png").stat().st_size > 0
    # SAC's batch had no seed done: it trained all five, and is finished too
    assert paper_tasks.state(paper_tasks.CAMPAIGN[1].run_dir(tmp_path / "runs")) == "done"
    # a failed seed's process: the queue goes on and exits 1
    failing = paper_tasks.CAMPAIGN[2]
    monkeypatch.setattr(paper_tasks.Batch, "seed_command", lambda self, directory, seed: [sys.executable, "-c", "raise SystemExit(4)"])
    assert paper_tasks.per_seed([failing], tmp_path / "runs", logs, pinned.usable_cores()[:1], nice=5, poll_seconds=0.05) == 1
    assert paper_tasks.state(failing.run_dir(tmp_path / "runs")) == "new"
