"""Command line: train STAC on a Brax/MJX env with one compiled program.

    python train.py --env humanoid --num_envs 16      # from a checkout
    stac-train --env humanoid --num_envs 16           # the installed console script

Every flag is a field of stac_brax.config.Config; unset ones take the env's
paper preset (Table 5). Bad input exits with a one-line error and code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
import typing
from typing import get_args, get_origin

from stac_brax.config import BETA_RULES, Config, ConfigError, field_help, requested_workers


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (``prog: error: ...``), exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _widths(text: str) -> tuple:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None
    return widths


def _beta(text: str):
    if text.strip().lower() in BETA_RULES:
        return text.strip().lower()
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, auto or bandit, got '{text}'") from None


def _numbers(text: str) -> tuple:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got '{text}'") from None


def build_parser(explicit_only: bool = False) -> argparse.ArgumentParser:
    """The CLI; with ``explicit_only`` parsing yields only the flags actually given."""
    parser = OneLineParser(
        prog="train.py",
        argument_default=argparse.SUPPRESS if explicit_only else None,
        description="Train Stochastic Actor-Critic (STAC) on a Brax/MJX env, the whole "
        "rollout-plus-update loop compiled into one JAX program.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    helps, types = field_help(), typing.get_type_hints(Config)
    for f in dataclasses.fields(Config):
        help_text = helps[f.name]
        if f.name == "hidden":
            parser.add_argument("--hidden", type=_widths, help=help_text + " (e.g. 256,256)",
                                **_default(f.default, explicit_only))
            continue
        if f.name == "sweep":
            parser.add_argument("--sweep", action="append", metavar="NAME=V1,V2,...", help=help_text,
                                **_default(None, explicit_only))
            continue
        kind = types[f.name]
        if f.name == "beta":  # a number, auto or bandit
            kind = _beta
        elif f.name == "beta_bandit_arms":
            parser.add_argument("--beta_bandit_arms", type=_numbers, help=help_text + " (e.g. 0,0.5,1)",
                                **_default(f.default, explicit_only))
            continue
        elif get_origin(kind) is not None:  # Optional[X]
            kind = next(a for a in get_args(kind) if a is not type(None))
        if kind is bool:
            parser.add_argument(f"--{f.name}", action=argparse.BooleanOptionalAction, help=help_text,
                                **_default(f.default, explicit_only))
        else:
            parser.add_argument(f"--{f.name}", type=kind, help=help_text, **_default(f.default, explicit_only))
    parser.add_argument("--resume", metavar="RUN_DIR", help="Continue the interrupted run in RUN_DIR from its "
                        "last checkpoint, with its stored config (flags given must agree with it).")
    parser.add_argument("--overwrite", action="store_true", help="Replace an existing --out directory.")
    parser.add_argument("--no_progress", action="store_true", help="Hide the progress bar and messages.")
    parser.add_argument("--compile_cache", metavar="DIR", help="Persistent compilation cache directory "
                        "(default: $STAC_BRAX_COMPILE_CACHE, else $XDG_CACHE_HOME/stac_brax/jax or "
                        "~/.cache/stac_brax/jax); a second run of the same programs loads them in seconds.")
    parser.add_argument("--no_compile_cache", action="store_true", help="Compile without the persistent cache "
                        "(also: STAC_BRAX_COMPILE_CACHE=off).")
    return parser


def _default(value, explicit_only):
    return {} if explicit_only else {"default": value}


_CLI_ONLY = ("resume", "overwrite", "no_progress", "compile_cache", "no_compile_cache")


def resume_config(run_dir: str, explicit: dict, check_lock: bool = True) -> Config:
    """The stored config of ``run_dir``; refuses flags that disagree with it."""
    from stac_brax import run_io, run_state

    run_state.check_resumable(run_dir, check_lock=check_lock)
    stored = run_io.load_config(run_dir)
    for name, value in explicit.items():
        if name in _CLI_ONLY:
            continue
        if name == "env":
            from stac_brax import envs

            try:
                value = envs.canonical_name(value) if value.lower() != stored.env.lower() else stored.env
            except ValueError as err:
                raise ConfigError(str(err)) from None
        if name == "sweep":
            value = tuple(value)
        if getattr(stored, name) != value:
            raise ConfigError(f"--resume {run_dir}: the run has {name}={getattr(stored, name)!r}, "
                              f"not {value!r}; drop --{name} or start a new run")
    return stored


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is, so that it stops as Ctrl-C stops it (its last
    checkpoint named, the resume command printed)."""

    signal_name, exit_code = "SIGTERM", 128 + 15


def _raise_terminated(signum, frame):
    raise Terminated()


def main(argv=None) -> int:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv) -> int:
    args = vars(build_parser().parse_args(argv))
    resume, overwrite, progress = args.pop("resume"), args.pop("overwrite"), not args.pop("no_progress")
    cache_dir, no_cache = args.pop("compile_cache"), args.pop("no_compile_cache")
    from stac_brax import compile_cache, distributed, run_io, runner, workers

    try:
        compile_cache.enable(cache_dir, disabled=no_cache, for_subprocesses=True)

        distributed.maybe_initialize()  # multi-host: join jax.distributed before any device is used

        if resume is not None:
            explicit = vars(build_parser(explicit_only=True).parse_args(argv))
            cfg = resume_config(resume, explicit, check_lock=distributed.is_lead())
            if workers.is_worker_batch(Path(resume)):  # decided by the files, not by today's cores
                workers.train(cfg, Path(resume), progress=progress, resume=True)
            else:
                runner.train(cfg, progress=progress, resume=resume)
        else:
            args["sweep"] = tuple(args["sweep"] or ())
            cfg = Config(**args)
            # Several workers: prepared (and so validated) before any worker starts.
            setup = runner.prepare(cfg) if requested_workers(cfg) != 1 else None
            if setup is not None and workers.count(setup.cfg) > 1:
                run_dir = Path(cfg.out or run_io.default_run_dir(setup.cfg))
                workers.train(setup.cfg, run_dir, progress=progress, overwrite=overwrite,
                              checkpoint_bytes=runner.checkpoint_bytes(setup))
            else:  # stored as what it resolved to, so that a --resume elsewhere trains alike
                runner.train(dataclasses.replace(cfg, workers="1"), progress=progress, overwrite=overwrite,
                             setup=setup)
    except (run_io.WriteFailed, run_io.Stopped) as err:
        print(f"train.py: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt as stop:  # before training began: nothing to resume
        print(f"train.py: stopped by {getattr(stop, 'signal_name', 'Ctrl-C')} before training began; "
              "nothing to resume", file=sys.stderr)
        return getattr(stop, "exit_code", 130)
    except workers.WorkerError as err:
        print(f"train.py: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # a write outside a training run's own (a --workers batch's layout, its summary)
        print(f"train.py: cannot write {err.filename or 'a file'}: {run_io.os_reason(err)}", file=sys.stderr)
        return 1
    except ConfigError as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError as err:
        print(f"train.py: diverged: {err}", file=sys.stderr)
        return 3
    return 0


def one_line(err: BaseException) -> str:
    """An error's message on one line, at most 300 characters."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


if __name__ == "__main__":
    sys.exit(main())
