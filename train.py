"""Command line: train STAC on a Brax/MJX env with one compiled program.

    python train.py --env humanoid --num_envs 16

Every flag is a field of stac_brax.config.Config; unset ones take the env's
paper preset (Table 5). Bad input exits with a one-line error and code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Optional, get_args, get_origin

from stac_brax.config import Config, ConfigError, field_docs


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _widths(text: str) -> tuple:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None
    return widths


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="train.py",
        description="Train Stochastic Actor-Critic (STAC) on a Brax/MJX env, the whole "
        "rollout-plus-update loop compiled into one JAX program.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = field_docs()
    for f in dataclasses.fields(Config):
        help_text = docs.get(f.name, "")
        if f.name == "hidden":
            parser.add_argument("--hidden", type=_widths, default=f.default, help=help_text + " (e.g. 256,256)")
            continue
        kind = f.type if isinstance(f.type, type) else eval(f.type, {"Optional": Optional})
        if get_origin(kind) is not None:  # Optional[X]
            kind = next(a for a in get_args(kind) if a is not type(None))
        if kind is bool:
            parser.add_argument(f"--{f.name}", action=argparse.BooleanOptionalAction, default=f.default,
                                help=help_text)
        else:
            parser.add_argument(f"--{f.name}", type=kind, default=f.default, help=help_text)
    parser.add_argument("--no_progress", action="store_true", help="Hide the progress bar.")
    return parser


def main(argv=None) -> int:
    args = vars(build_parser().parse_args(argv))
    progress = not args.pop("no_progress")
    try:
        from stac_brax import runner

        runner.train(Config(**args), progress=progress)
    except ConfigError as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError as err:
        print(f"train.py: diverged: {err}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
