"""Tables and figures over many runs: the paper's Tables 1-2 and Figures 5-16.

    python -m stac_brax.report RUN_DIR [RUN_DIR ...] [--out DIR]

A RUN_DIR is a run directory (config.json + metrics.csv) or a directory
holding run directories (a ``--seeds``/``--sweep`` batch, or a folder of
runs); every run found at its budget is used (below). Runs are grouped into cells by env and by
*setting*: the algorithm plus every config field that varies between runs of
that algorithm on that env (e.g. beta and dropout in a sweep); runs that
differ only in seed are the seeds of one cell.

Writes to ``--out`` (default ``report/`` inside the first RUN_DIR):
  table1_final_return.{md,csv}   final eval return, mean +- std over seeds
  table2_mean_return.{md,csv}    eval return averaged over the whole run, mean +- std over seeds
  value_error_second_half.{md,csv}  value error averaged over the evaluations past half of each run's
                                 budget (Figure 6 as one number: > 0 overestimates), mean +- std over seeds
  beta_second_half.{md,csv}      beta the same way, for the settings that log it (--beta bandit: the beta
                                 its arm probabilities expect): where a beta rule settles
  differences.{md,csv}           each setting against its env's STAC at Table 5's beta and dropout:
                                 the differences of the Table 1-2 means, the standard error of each
                                 difference and the difference in those standard errors
  returns_<env>.png              eval return against transitions, mean with shaded std over seeds
                                 (<env> with ':' and other characters unsafe in file names as '_':
                                 gym:Humanoid-v4 -> gym_Humanoid-v4)
  value_error_<env>.png          value-estimation error (critic mu minus realised soft return)
  beta_<env>.png                 beta over training, for the settings that log it (STAC's --beta auto,
                                 TOP-SAC's optimism; for --beta bandit the beta its arm probabilities
                                 expect)
  summary_normalised.png         (--paper) every task's final returns over the paper's STAC mean
  efficiency.png                 (--cost CSV) final return against measured ms of updates per transition
                                 (ms per update x UTD), a panel per task (the paper's computation-efficiency claim; benchmarks/compute_table.py
                                 --csv writes the CSV)
One row per env, one column per setting. A run that diverged, and a run short
of its budget (still training, or stopped early), are left out of every table
and figure and named under each Markdown table; ``--unfinished`` keeps the
short ones, their last evaluation as the final one. With ``--paper`` the tables also get
the paper's own figures (Tables 1-2, stac_brax/paper_results.py) in a column
"<ALGO> (paper)" beside each algorithm of the report, for the paper's tasks.

The runs are read by stac_brax/run_stats.py and drawn by stac_brax/figures.py.
"""

from __future__ import annotations

import argparse
import csv
import io
import re
import sys
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from stac_brax import compile_cache, figures, paper_results, provenance, run_io
from stac_brax import config as config_lib
from stac_brax.config import ConfigError
from stac_brax.run_stats import (Figure, beta_column, diverged, final_return, find_runs, group_runs, mean_std,
                                 run_average, second_half_mean, split_by_budget)


def file_stem(env: str) -> str:
    """``env`` as a portable file-name part: ``gym:Humanoid-v4`` -> ``gym_Humanoid-v4`` (no ':' for
    Windows checkouts and Markdown links)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", env)


def paper_figures(cells: dict, table: dict) -> dict:
    """{env: {"<ALGO> (paper)": Figure}}: the paper's figure for each algorithm and task of ``cells``.

    ``table`` is paper_results.FINAL_RETURN or AVERAGE_RETURN. Envs that are
    not one of the paper's tasks, algorithms it did not run (REDQ, DroQ at a
    UTD other than 1 or 5) and figures it does not give are left out.
    """
    out = defaultdict(dict)
    for env, by_setting in cells.items():
        row = table.get(paper_results.task_id(env), {})
        for runs in by_setting.values():
            column = paper_results.paper_column(runs[0].config)
            if column in row:
                mean, std = row[column] if isinstance(row[column], tuple) else (row[column], None)
                out[env][f"{column} (paper)"] = Figure(mean, std, paper_results.RUNS_PER_FIGURE, True)
    return dict(out)


def tables(cells: dict, paper: bool = False) -> dict:
    """{"final": {env: {setting: Figure}}, "average", "value_error", "beta": ...} over each cell's seeds.

    "value_error" and "beta" are :func:`second_half_mean` of the value error and of the
    :func:`beta_column`; a run not yet past half its budget is left out of them, and a cell
    with no such run (or, for "beta", no beta) too. ``paper``: add the paper's own Table 1 /
    Table 2 figures beside each algorithm (the paper gives no value-error or beta figures).
    """
    final = {env: {label: mean_std([final_return(r) for r in runs]) for label, runs in by_setting.items()}
             for env, by_setting in cells.items()}
    average = {env: {label: mean_std([run_average(r) for r in runs]) for label, runs in by_setting.items()}
               for env, by_setting in cells.items()}
    late = {"value_error": {}, "beta": {}}
    for env, by_setting in cells.items():
        for label, runs in by_setting.items():
            for key, column in (("value_error", "value_error"), ("beta", beta_column(runs))):
                values = [v for v in (second_half_mean(r, column) for r in runs) if v is not None] if column else []
                if values:
                    late[key].setdefault(env, {})[label] = mean_std(values)
    if paper:
        for ours, theirs in ((final, paper_results.FINAL_RETURN), (average, paper_results.AVERAGE_RETURN)):
            for env, from_paper in paper_figures(cells, theirs).items():
                ours[env].update(from_paper)
    return {"final": final, "average": average, **late}


def reference_setting(env: str, by_setting: dict) -> Optional[str]:
    """The label of ``env``'s STAC setting at Table 5's beta and dropout, the one the paper's
    STAC column reports; None where the runs have none, or more than one (a sweep over
    another field)."""
    preset = config_lib.Config(env=env).preset
    if preset is None:
        return None
    matching = [label for label, runs in by_setting.items()
                if runs[0].config["algo"] == "stac" and runs[0].config["beta"] == preset.beta
                and runs[0].config["dropout"] == preset.dropout]
    return matching[0] if len(matching) == 1 else None


class Difference(NamedTuple):
    """A setting's mean minus its reference's, and the standard error of that difference."""

    against: str
    difference: float
    standard_error: float

    @property
    def gap(self) -> float:
        """The difference in standard errors of the difference (inf where both spreads are 0)."""
        if self.standard_error == 0:
            return 0.0 if self.difference == 0 else float(np.copysign(np.inf, self.difference))
        return self.difference / self.standard_error


def differences(cells: dict, both: dict) -> dict:
    """{"final"/"average": {env: {setting: Difference}}}: each of our settings against its env's
    :func:`reference_setting`, for Tables 1 and 2.

    The standard error of a difference of two means over n_a and n_b seeds is
    sqrt(std_a^2 / n_a + std_b^2 / n_b), with the tables' std over seeds (numpy's, ddof 0).
    Envs without a reference are left out.
    """
    out = {"final": {}, "average": {}}
    for env, by_setting in cells.items():
        reference = reference_setting(env, by_setting)
        if reference is None:
            continue
        for key in out:
            ref = both[key][env][reference]
            for label in by_setting:
                if label != reference:
                    ours = both[key][env][label]
                    error = float(np.sqrt(ours.std ** 2 / ours.n + ref.std ** 2 / ref.n))
                    out[key].setdefault(env, {})[label] = Difference(reference, ours.mean - ref.mean, error)
    return out


def differences_markdown(diffs: dict) -> str:
    lines = ["**Against each env's STAC at Table 5's beta and dropout** (difference of the means over "
             "seeds; SE: the standard error of that difference; gap: the difference in SEs)", "",
             "| env | setting | against | final return | SE | gap | run average | SE | gap |",
             "|---" * 9 + "|"]
    for env, row in sorted(diffs["final"].items()):
        for label, final in sorted(row.items()):
            average = diffs["average"][env][label]
            lines.append(f"| {env} | {label} | {final.against} | {final.difference:+.1f} | {final.standard_error:.1f} "
                         f"| {final.gap:+.2f} | {average.difference:+.1f} | {average.standard_error:.1f} "
                         f"| {average.gap:+.2f} |")
    return "\n".join(lines) + "\n"


def differences_csv(diffs: dict) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["env", "setting", "against", "table", "difference", "standard_error", "gap"])
    for key in ("final", "average"):
        for env, row in sorted(diffs[key].items()):
            for label, diff in sorted(row.items()):
                writer.writerow([env, label, diff.against, key, f"{diff.difference:.4f}",
                                 f"{diff.standard_error:.4f}", f"{diff.gap:.4f}"])
    return buf.getvalue()


def _cell_text(figure: Figure, decimals: int = 1) -> str:
    # The paper's figures are printed as it prints them, ours to ``decimals``.
    number = "{:g}" if figure.from_paper else f"{{:.{decimals}f}}"
    text = number.format(figure.mean)
    if figure.std is not None:
        text += " +- " + number.format(figure.std)
    return f"{text} (n={figure.n})"


def table_markdown(table: dict, title: str, decimals: int = 1) -> str:
    """``table`` ({env: {setting: Figure}}) as Markdown, a row per env, our figures to ``decimals``."""
    columns = sorted({label for row in table.values() for label in row})
    lines = [f"**{title}** (mean +- std over seeds; n = seeds)", "",
             "| env | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for env, row in sorted(table.items()):
        cells = [_cell_text(row[c], decimals) if c in row else "" for c in columns]
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(table: dict) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["env", "setting", "mean", "std", "seeds"])
    for env, row in sorted(table.items()):
        for label, figure in sorted(row.items()):
            std = "" if figure.std is None else f"{figure.std:.4f}"
            writer.writerow([env, label, f"{figure.mean:.4f}", std, figure.n])
    return buf.getvalue()


# (key of :func:`tables`, file stem, title, decimals) of each table the report writes.
TABLES = (("final", "table1_final_return", "Table 1: final eval return", 1),
          ("average", "table2_mean_return", "Table 2: eval return averaged over the run", 1),
          ("value_error", "value_error_second_half",
           "Value error (mu - realised soft return), mean over the second half of the budget", 1),
          ("beta", "beta_second_half", "Beta, mean over the second half of the budget (bandit: expected beta)", 2))


def left_out_note(broken: list, short: list, unfinished: bool) -> str:
    """The lines under each Markdown table naming the runs that diverged and those short of their
    budget (:func:`stac_brax.run_stats.split_by_budget`); '' where there are none."""
    lines = []
    if broken:
        lines.append("Diverged, left out: " + ", ".join(
            f"{run.path} (last evaluation at {run.rows[-1]['env_steps']:,.0f} transitions: {diverged(run)})"
            for run in broken) + ".")
    if short:
        lines.append(f"Short of their budget, {'kept as they stand' if unfinished else 'left out'}: " + ", ".join(
            f"{run.path} ({run.rows[-1]['env_steps']:,.0f} of {run.config['total_steps']:,} transitions)"
            for run in short) + ".")
    return "".join(f"\n{line}\n" for line in lines)


def write_report(paths, out: Path, paper: bool = False, cost: Optional[Path] = None,
                 unfinished: bool = False) -> list:
    """Writes the tables and figures of the runs under ``paths`` to ``out``; returns the files.

    ``paper``: the tables also get the paper's figures beside each algorithm.
    ``cost``: a cost table (:func:`stac_brax.figures.read_costs`): also draws ``efficiency.png``.
    ``unfinished``: keep the runs short of their budget, their last evaluation as the final one.
    Runs that diverged, and by default the runs short of their budget, are left out
    (:func:`stac_brax.run_stats.split_by_budget`), and each Markdown table names them.
    """
    costs = figures.read_costs(Path(cost)) if cost else None
    found = find_runs(paths)
    if not found:
        raise ConfigError(f"no run under {', '.join(map(str, paths))} has an evaluation yet")
    runs, broken, short = split_by_budget(found, unfinished)
    note = left_out_note(broken, short, unfinished)
    if not runs:
        raise ConfigError("no run to report: " + " ".join(note.split())
                          + (" --unfinished reports the short ones as they stand" if short and not unfinished else ""))
    cells = group_runs(runs)
    out.mkdir(parents=True, exist_ok=True)
    both = tables(cells, paper)
    written = []
    diffs = differences(cells, both)
    # a table without a cell (no run logs beta) is not written
    outputs = [(f"{stem}{suffix}", text) for key, stem, title, decimals in TABLES if both[key]
               for suffix, text in ((".md", table_markdown(both[key], title, decimals) + note),
                                            (".csv", table_csv(both[key])))]
    if diffs["final"]:
        outputs += [("differences.md", differences_markdown(diffs) + note), ("differences.csv", differences_csv(diffs))]
    for name, text in outputs:
        run_io.atomic_write_text(out / name, text)
        written.append(out / name)
    for env, by_setting in cells.items():
        for metric, stem, ylabel in (("eval_return", "returns", "episode return"),
                                     ("value_error", "value_error", "value error (mu - realised soft return)")):
            path = out / f"{stem}_{file_stem(env)}.png"
            figures.plot_cells(by_setting, metric, path, f"{env}: {ylabel}", ylabel)
            written.append(path)
        column = {label: found for label, runs in by_setting.items() if (found := beta_column(runs))}
        logging_beta = {label: by_setting[label] for label in column}
        if logging_beta:
            path = out / f"beta_{file_stem(env)}.png"
            ylabel = "beta (bandit: expected beta)" if "beta_expected" in column.values() else "beta"
            figures.plot_cells(logging_beta, column, path, f"{env}: beta over training", ylabel)
            written.append(path)
    if paper and figures.plot_summary(cells, out / "summary_normalised.png"):
        written.append(out / "summary_normalised.png")
    if costs and figures.plot_efficiency(cells, costs, out / "efficiency.png"):
        written.append(out / "efficiency.png")
    run_io.atomic_write_text(out / "provenance.txt", provenance_text(paths) + "\n")
    written.append(out / "provenance.txt")
    return written


def _last_transitions(run_dir: Path) -> float:
    rows = run_io.read_metrics_csv(run_dir / "metrics.csv")
    return rows[-1]["env_steps"] if rows else 0


def provenance_text(paths) -> str:
    """Where the runs under ``paths`` came from (their provenance.json), and whether their commits differ.

    A batch's runs that trained in processes of their own (``<batch>/seed<k>/provenance.json``)
    are listed under the batch, each with its own segments; those records are the ones its
    rows come from. Where every run has its own record, the batch's own record describes an
    earlier attempt at the whole batch whose rows the runs replaced, and is marked so; where
    some have one, the batch's record is the others'.
    """
    lines, commits = [], set()
    for path in map(Path, paths):
        segments = provenance.read(path) or provenance.read(path.parent)
        runs = sorted(run for run in path.iterdir() if (run / "metrics.csv").is_file()) if path.is_dir() else []
        own = {run.name: provenance.read(run) for run in runs if provenance.read(run)}
        lines.append(f"{path}:")
        if not segments and not own:
            lines.append("  no provenance.json (written by versions before it existed)")
        if segments and own:
            without = [run.name for run in runs if run.name not in own]
            lines.append(f"  {', '.join(without)}, trained in the batch's process:" if without else
                         "  an earlier attempt at the whole batch (abandoned: its rows were replaced by "
                         "the runs' own, below):")
        indent = "    " if segments and own else "  "
        lines.extend(indent + line for line in provenance.describe(segments).splitlines())
        if segments and not (own and len(own) == len(runs)):
            recorded = segments[-1]["last_transition"]
            reached = max(int(_last_transitions(run)) for run in runs if run.name not in own) if runs else recorded
            if reached > recorded:
                lines.append(f"{indent}transitions {recorded}-{reached}: not recorded (the rows reach {reached}; "
                             "the process that trained them did not record its end)")
        for name, run_segments in own.items():
            lines.append(f"  {name}, trained in its own process:")
            lines.extend(f"    {line}" for line in provenance.describe(run_segments).splitlines())
            commits.update(s.get("commit") for s in run_segments)
        if not (own and len(own) == len(runs)):  # an abandoned attempt's commits are not the rows'
            commits.update(s.get("commit") for s in segments)
    if len(commits) > 1:
        lines.append(f"note: these runs come from {len(commits)} different commits")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stac_brax.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", help="output directory (default: RUN_DIR/report of the first RUN_DIR)")
    parser.add_argument("--paper", action="store_true",
                        help="add the paper's Table 1/2 figures beside each algorithm, for the paper's tasks")
    parser.add_argument("--cost", metavar="CSV",
                        help="ms per update by algorithm (benchmarks/compute_table.py --csv): also draw "
                             "efficiency.png, final return against cost per update")
    parser.add_argument("--unfinished", action="store_true",
                        help="keep runs short of their budget (total_steps), their last evaluation as the final "
                             "one (default: leave them out and name them under each table; runs that diverged "
                             "are always left out)")
    args = parser.parse_args(argv)
    compile_cache.enable()
    try:
        out = Path(args.out) if args.out else Path(args.run_dirs[0]) / "report"
        if not out.is_dir():
            run_io.check_writable(out)
        written = write_report(args.run_dirs, out, args.paper, args.cost, args.unfinished)
    except ConfigError as err:
        print(f"report: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the run directories are only read: a failed write loses nothing of them
        print(f"report: error: cannot write {err.filename or 'a report file'}: {run_io.os_reason(err)}; "
              "the runs are unchanged; fix it (or choose another --out) and run the command again", file=sys.stderr)
        return 1
    for path in written:
        if path.suffix == ".md":
            print(path.read_text())
    print("Provenance\n" + provenance_text(args.run_dirs))
    print(f"wrote {len(written)} files to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
