"""The UTD wall-clock benchmark's pieces: its train.py commands parse, and time-to-return reads the rows right."""

import importlib.util
from fractions import Fraction
from pathlib import Path

from stac_brax import run_io
from stac_brax.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("utd_wallclock", REPO / "benchmarks" / "utd_wallclock.py")
utd_wallclock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(utd_wallclock)


def _rows(returns, seconds_per_eval=10.0, steps_per_eval=1000):
    return [{"env_steps": (i + 1) * steps_per_eval, "eval_return": r, "train_seconds": (i + 1) * seconds_per_eval}
            for i, r in enumerate(returns)]


def test_commands_parse_and_give_every_config_the_same_updates(tmp_path):
    for num_envs, utd in utd_wallclock.CONFIGS:
        assert num_envs * utd == 16  # the same updates per vector step
        command = utd_wallclock.run_command("hopper", num_envs, utd, 2, 1000, 10, tmp_path / "run", start_steps=500)
        args = build_parser().parse_args(command[2:])
        assert (args.total_steps - args.start_steps) * args.utd == 1000 and args.start_steps == 500
        assert args.total_steps // args.eval_every == 10
        assert args.num_envs == num_envs and args.seed == 2
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / run_io.RESUME_FILE).write_bytes(b"")
    assert "--resume" in utd_wallclock.run_command("hopper", 16, Fraction(1), 0, 1000, 10, tmp_path / "run")


def test_time_to_return_is_the_first_evaluation_at_the_target():
    assert utd_wallclock.time_to_return(_rows([5, 50, 20, 80]), 50) == (20.0, 2000)
    assert utd_wallclock.time_to_return(_rows([5, 49]), 50) is None
    table = utd_wallclock.summarize({"a": [_rows([5, 60]), _rows([70, 70]), _rows([1, 2])]}, 50)
    assert table == [{"config": "a", "reached": "2/3", "seconds": "15 +- 5", "transitions": "1500 +- 500",
                      "final return": f"{(60 + 70 + 2) / 3:.1f} +- {__import__('numpy').std([60, 70, 2]):.1f}"}]
    assert utd_wallclock.markdown(table).count("\n") == 2
