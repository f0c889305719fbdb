"""Faults a user causes or meets end in one line that says what to do, with nothing lost.

Faults are injected without root: the writes of stac_brax.run_io are made to fail with
ENOSPC (midway through the file), EACCES or EROFS (at opening it). Each fault asserts the
one-line message, the exit code or exception, that no temporary file is left, that the
files written before are intact, and that a ``--resume`` after the fault is lifted
continues with the rows of an uninterrupted run. A truncated resume file and a resume
file of another config are in tests/test_resume.py (test_bad_resume_inputs_fail_in_one_line).
"""

import errno
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import pytest

from stac_brax import cli, report, run_io, run_state, runner
from stac_brax.config import ConfigError
from stac_brax.replay_buffer import buffer_bytes
from tests.conftest import TINY, without_timings
from tests.test_cli import ROOT
from tests.test_resume import tiny_flags

CHECKPOINT_EVERY = 800  # checkpoints at 800, 1600, 2400, 3000; evaluations at 1000, 2000, 3000
CFG = TINY.__class__(**{**TINY.__dict__, "checkpoint_every": CHECKPOINT_EVERY})


def fail_the_write(monkeypatch, name: str, occurrence: int, code: int):
    """The ``occurrence``-th atomic write of a file called ``name`` fails with ``code``: ENOSPC after
    part of the file is written, the others when the file is opened. Returns the paths failed."""
    original, seen, failed = run_io.atomic_write, {"n": 0}, []

    def atomic_write(path, write):
        if Path(path).name == name:
            seen["n"] += 1
            if seen["n"] == occurrence:
                failed.append(Path(path))
                if code == errno.ENOSPC:
                    def write_part(f):
                        f.write(b"x" * 100)
                        raise OSError(code, os.strerror(code))
                    return original(path, write_part)
                raise OSError(code, os.strerror(code), str(path))
        return original(path, write)

    monkeypatch.setattr(run_io, "atomic_write", atomic_write)
    return failed


# (file, occurrence, transitions of the last intact checkpoint): the checkpoint's first file
# (resume.npz at 1600), its last (provenance.json, whose 3rd write closes the segment at 1600),
# and the evaluation row between two checkpoints (metrics.csv at 2000).
WRITES = [("resume.npz", 2, 800), ("provenance.json", 3, 1600), ("metrics.csv", 2, 1600)]
CAUSES = [(errno.ENOSPC, "no space left on the device", "free space"),
          (errno.EACCES, "permission denied", "make it writable"),
          (errno.EROFS, "read-only file system", "make it writable")]


@pytest.mark.parametrize("name, occurrence, intact", WRITES)
@pytest.mark.parametrize("code, reason, fix", CAUSES)
def test_a_failed_write_stops_in_one_line_and_resume_continues_exactly(
        name, occurrence, intact, code, reason, fix, tiny_setup, tiny_compiled, tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "run"
    failed = fail_the_write(monkeypatch, name, occurrence, code)
    with pytest.raises(run_io.WriteFailed) as caught:
        runner.train(CFG, out=str(out), progress=False, setup=tiny_setup, compiled=tiny_compiled)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"cannot write {failed[0]}: {reason}; stopped at ")
    assert f"the last intact checkpoint holds {intact} transitions ({out / run_io.RESUME_FILE})" in message
    assert message.endswith(f"{fix}, then continue with: python train.py --resume {out}")
    assert not list(out.glob(".*.tmp")), "a temporary file was left behind"
    assert run_state.read_run_state(out / run_io.RESUME_FILE)["progress"]["env_steps"] == intact
    written = [r["env_steps"] for r in run_io.read_metrics_csv(out / "metrics.csv")]
    assert written == [1000, 2000][:len(written)] and written  # the rows before the fault, whole

    monkeypatch.undo()  # the fault is lifted
    run_io.unlock(out)  # the stopped process would have ended, and its lock with it
    resumed = runner.train(CFG, progress=False, setup=tiny_setup, compiled=tiny_compiled, resume=str(out))
    assert without_timings(resumed.rows) == without_timings(tiny_run.rows)
    assert without_timings(run_io.read_metrics_csv(out / "metrics.csv")) == without_timings(tiny_run.rows)


def test_the_command_line_says_it_in_one_line_with_exit_1(tiny_setup, tiny_compiled, tmp_path, monkeypatch, capsys):
    fail_the_write(monkeypatch, "resume.npz", 1, errno.ENOSPC)
    monkeypatch.setattr(runner, "prepare", lambda cfg: tiny_setup)
    monkeypatch.setattr(runner, "compile_announced", lambda *args, **kwargs: tiny_compiled)
    code = cli.main([*tiny_flags(), "--checkpoint_every", "800", "--out", str(tmp_path / "run"), "--no_progress"])
    assert code == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: cannot write ") and "no space left" in lines[0]
    assert "no resume checkpoint was written yet" in lines[0] and lines[0].endswith("start it again with --overwrite")
    assert "(the first was due at 800 transitions)" in lines[0]  # its write is what failed


@pytest.mark.parametrize("env_steps, says", [(4000, "the first comes at 5000"), (5040, "the first was due at 5000")])
def test_a_stop_before_the_first_checkpoint_says_when_it_is_due(env_steps, says):
    # 5040: stopped in the evaluation at 5040 transitions, before the checkpoint due at 5000 was written.
    run = types.SimpleNamespace(checkpointed=None, counters=types.SimpleNamespace(next_checkpoint=5000,
                                                                                 env_steps=env_steps))
    assert runner._last_checkpoint(run) == f"no resume checkpoint was written yet ({says} transitions)"


@pytest.mark.parametrize("stop, name, code", [(KeyboardInterrupt(), "Ctrl-C", 130), (cli.Terminated(), "SIGTERM", 143)])
def test_a_stop_during_a_checkpoint_write_keeps_the_previous_one(stop, name, code, tiny_setup, tiny_compiled,
                                                                 tiny_run, tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM in the middle of writing the resume file at 1600: the one of 800 stays."""
    out = tmp_path / "run"
    original, calls = run_io.atomic_write, []

    def atomic_write(path, write):
        if Path(path).name == run_io.RESUME_FILE:
            calls.append(path)
            if len(calls) == 2:
                def write_part(f):
                    f.write(b"x" * 100)
                    raise stop
                return original(path, write_part)
        return original(path, write)

    monkeypatch.setattr(run_io, "atomic_write", atomic_write)
    with pytest.raises(run_io.Stopped) as caught:
        runner.train(CFG, out=str(out), progress=False, setup=tiny_setup, compiled=tiny_compiled)
    assert caught.value.exit_code == code
    assert str(caught.value) == (f"stopped by {name} at 1600 transitions; the last intact checkpoint holds 800 "
                                 f"transitions ({out / run_io.RESUME_FILE}); continue with: python train.py "
                                 f"--resume {out}")
    assert not list(out.glob(".*.tmp"))
    monkeypatch.undo()
    run_io.unlock(out)
    resumed = runner.train(CFG, progress=False, setup=tiny_setup, compiled=tiny_compiled, resume=str(out))
    assert without_timings(resumed.rows) == without_timings(tiny_run.rows)


@pytest.mark.slow  # minutes of training on 2 cores: `pytest -m slow`
def test_sigterm_mid_run_says_what_was_saved_and_the_resume_completes(tmp_path):
    cfg = TINY.__class__(**{**TINY.__dict__, "total_steps": 8000, "eval_every": 2000})
    out = tmp_path / "stopped"
    args = [sys.executable, str(ROOT / "train.py"), *tiny_flags(cfg), "--checkpoint_every", "1000",
            "--out", str(out), "--no_progress"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (out / run_io.RESUME_FILE).exists():
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be stopped: " + proc.stderr.read()[-500:]
    proc.send_signal(signal.SIGTERM)
    stderr = proc.communicate(timeout=120)[1]
    assert proc.returncode == 143, stderr[-2000:]
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("train.py: stopped by SIGTERM at "), lines
    assert "the last intact checkpoint holds" in lines[0] and lines[0].endswith(f"python train.py --resume {out}")
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(out), "--no_progress"],
                            capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert [r["env_steps"] for r in run_io.read_metrics_csv(out / "metrics.csv")] == [2000, 4000, 6000, 8000]


def test_ctrl_c_while_compiling_says_nothing_is_saved(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "compile_announced", interrupted)
    assert cli.main([*tiny_flags(), "--out", str(tmp_path / "run"), "--no_progress"]) == 130
    assert capsys.readouterr().err.strip() == "train.py: stopped by Ctrl-C before training began; nothing to resume"


def _not_compiled(*args, **kwargs):
    raise AssertionError("compiled before the output was checked")


@pytest.mark.parametrize("case, message", [
    ("proc", "cannot be created: /proc: it does not take new files"),
    ("under_a_file", "is a file, not a directory"),
    ("read_only", "read-only file system"),
    ("no_permission", "permission denied"),
])
def test_an_out_that_cannot_be_written_is_refused_before_compiling(case, message, tmp_path, monkeypatch, capsys):
    (tmp_path / "a_file").write_text("")
    out = {"proc": "/proc/forbidden/run", "under_a_file": tmp_path / "a_file" / "run"}.get(case, tmp_path / "x" / "run")
    if case in ("read_only", "no_permission"):  # what root cannot be refused by chmod: a mount, an ACL
        code = errno.EROFS if case == "read_only" else errno.EACCES

        def mkdtemp(*args, **kwargs):
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(run_io.tempfile, "mkdtemp", mkdtemp)
    monkeypatch.setattr(runner, "compile_announced", _not_compiled)
    monkeypatch.setattr(runner, "prepare", _not_compiled)
    assert cli.main([*tiny_flags(), "--out", str(out), "--no_progress"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"train.py: error: output directory {out} ") and message in lines[0]


def test_disk_space_is_checked_before_compiling(tiny_setup, tmp_path, monkeypatch, capsys):
    needed = runner.checkpoint_bytes(tiny_setup)
    buffer = buffer_bytes(tiny_setup.cfg.buffer_capacity, tiny_setup.env.observation_size, tiny_setup.env.action_size)
    assert buffer < needed < 2 * buffer  # the replay buffer is most of it
    monkeypatch.setattr(runner, "prepare", lambda cfg: tiny_setup)
    monkeypatch.setattr(runner, "compile_announced", _not_compiled)
    monkeypatch.setattr(run_io, "free_bytes", lambda path: needed // 2)
    assert cli.main([*tiny_flags(), "--out", str(tmp_path / "full"), "--no_progress"]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("train.py: error: not enough disk space: a checkpoint needs about ") and "\n" not in line
    assert not (tmp_path / "full").exists()
    # Room for one but not two: a warning in one line, and the run goes on.
    monkeypatch.setattr(run_io, "free_bytes", lambda path: needed * 3 // 2)
    run_io.check_space(tmp_path, needed)
    out = capsys.readouterr().out.strip()
    assert out.startswith("warning: a checkpoint needs about ") and "room for two" in out and "\n" not in out
    run_io.check_space(tmp_path, needed, twice=False)  # a resume: the old file is there already
    assert capsys.readouterr().out == ""


def test_two_processes_starting_on_one_new_directory_one_trains_one_is_refused(tmp_path):
    out, start = tmp_path / "new" / "run", time.time() + 3  # both importing by then, on a loaded machine too
    script = textwrap.dedent(f"""
        import time, sys
        from stac_brax import run_io
        from stac_brax.config import ConfigError
        time.sleep(max(0, {start} - time.time()))
        try:
            run_io.claim_new_dir({str(out)!r})
            run_io.write_json({str(out / "config.json")!r}, {{}})
            print("claimed"); time.sleep(8)  # held while the other one tries
        except ConfigError as err:
            print("refused:", err)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for _ in range(2)]
    outputs = sorted(p.communicate(timeout=120)[0].strip().splitlines()[-1] for p in procs)
    assert outputs[0] == "claimed" and outputs[1].startswith(f"refused: "), outputs
    assert str(out) in outputs[1] and "\n" not in outputs[1]


def test_a_directory_another_process_laid_out_meanwhile_is_refused(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")
    with pytest.raises(ConfigError, match="already exists .another process has just made it."):
        run_io.claim_new_dir(out)
    assert not (out / run_io.LOCK_FILE).exists()


def test_a_failing_dashboard_logger_is_dropped_and_the_run_goes_on(tiny_setup, tiny_compiled, tiny_run, tmp_path,
                                                                 monkeypatch, capsys):
    class Broken:
        def log(self, row, extra):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            pass

    original = runner.loggers.for_run
    monkeypatch.setattr(runner.loggers, "for_run", lambda *args: original(*args) + [Broken()])
    result = runner.train(TINY, out=str(tmp_path / "run"), progress=False, setup=tiny_setup, compiled=tiny_compiled)
    assert without_timings(result.rows) == without_timings(tiny_run.rows)
    said = [line for line in capsys.readouterr().out.splitlines() if "Broken failed" in line]
    assert said == ["Broken failed (OSError: [Errno 28] No space left on device); going on without it, "
                    "metrics.csv keeps every row"]


def test_the_report_says_a_failed_write_in_one_line(tiny_run, tmp_path, monkeypatch, capsys):
    (tmp_path / "a_file").write_text("")
    assert report.main([str(tiny_run.run_dir), "--out", str(tmp_path / "a_file" / "report")]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    fail_the_write(monkeypatch, "table1_final_return.md", 1, errno.ENOSPC)
    assert report.main([str(tiny_run.run_dir), "--out", str(tmp_path / "report")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"report: error: cannot write {tmp_path / 'report' / 'table1_final_return.md'}: no space left on "
                   "the device; the runs are unchanged; fix it (or choose another --out) and run the command again")
    assert not list((tmp_path / "report").glob(".*.tmp"))


def _mount_tmpfs(path: Path, size: str) -> str:
    """Mounts a tmpfs of ``size`` at ``path``; the reason it cannot, or ''."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return "needs root and mount"
    path.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return "" if result.returncode == 0 else f"mount -t tmpfs failed: {result.stderr.decode().strip()}"


def test_a_real_full_file_system(tiny_setup, tiny_compiled, tiny_run, tmp_path, capsys):
    """Room for one checkpoint (about 220 KB) but not two: warned at the start, stopped at the
    second checkpoint with the first intact, resumed elsewhere to the uninterrupted rows."""
    disk = tmp_path / "disk"
    why = _mount_tmpfs(disk, "320k")
    if why:
        pytest.skip(why)
    try:
        with pytest.raises(run_io.WriteFailed) as caught:
            runner.train(CFG, out=str(disk / "run"), progress=True, setup=tiny_setup, compiled=tiny_compiled)
        assert "room for two" in capsys.readouterr().out
        assert str(caught.value).startswith(f"cannot write {disk / 'run' / run_io.RESUME_FILE}: no space left")
        assert "the last intact checkpoint holds 800 transitions" in str(caught.value)
        assert not list((disk / "run").glob(".*.tmp"))
        run_io.unlock(disk / "run")
        shutil.copytree(disk / "run", tmp_path / "moved")
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    resumed = runner.train(CFG, progress=False, setup=tiny_setup, compiled=tiny_compiled, resume=str(tmp_path / "moved"))
    assert without_timings(resumed.rows) == without_timings(tiny_run.rows)


def test_a_failed_write_before_training_begins_says_so(tiny_setup, tiny_compiled, tmp_path, monkeypatch):
    failed = fail_the_write(monkeypatch, "config.json", 1, errno.EACCES)
    with pytest.raises(run_io.WriteFailed) as caught:
        runner.train(CFG, out=str(tmp_path / "run"), progress=False, setup=tiny_setup, compiled=tiny_compiled)
    assert str(caught.value) == (f"cannot write {failed[0]}: permission denied; no training had begun; fix it, "
                                 "then start it again with --overwrite")


def test_a_worker_whose_write_fails_reports_its_line_and_exit_code(tiny_run, monkeypatch, capsys):
    """The worker's line is its log's last, which the parent names when it stops every worker."""
    from stac_brax import workers

    def full_disk(*args, **kwargs):
        raise run_io.WriteFailed("cannot write x/worker0.resume.npz: no space left on the device; ...")

    monkeypatch.setattr(runner, "train", full_disk)
    assert workers.worker_main(str(tiny_run.run_dir), 0, False) == 1
    assert capsys.readouterr().err.strip() == "cannot write x/worker0.resume.npz: no space left on the device; ..."
