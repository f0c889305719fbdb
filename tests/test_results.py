"""Every figure the results pages quote, recomputed from the committed run files (no JAX compile).

The pages are README.md and results/README.md; the files are each batch's per-seed
metrics.csv, config.json and provenance.json under results/runs and results/diagnostics.
The figures are computed as ``stac_brax.report`` computes them: the final return is a
seed's last evaluation, the run average the mean of all its evaluations, and a batch's
figure the mean +- std (numpy's, over seeds) of those; a seed's value error over the
second half is the mean of its evaluations' ``value_error`` after half the budget (after
150k of 300k). A quoted number matches a figure when the figure rounds to it at the
precision it is quoted with.

What is checked:
- every "A +- B" of both pages is a batch's final return or run average, a paper figure
  (stac_brax/paper_results.py) or one of ``NOT_IN_FILES`` (figures of runs whose rows
  are not committed, each with the reason, which the page must still quote);
- every list of five per-seed figures is one batch's per-seed final returns, run
  averages or value errors over the second half, in seed order;
- every value error quoted "after 150k" is one of that section's task's batches';
- the adaptive-beta tables and the ant diagnostic table, cell by cell, against their batches;
- results/report and results/report_beta are what the report command on the page writes
  (tables and provenance.txt);
- every batch's seeds share one config but the seed, reach the budget, and have a
  provenance record for every transition of their rows, or are in ``NO_PROVENANCE``
  with the reason that results/README.md gives.
"""

from __future__ import annotations

import csv
from collections import defaultdict
import re
import shlex
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from stac_brax import paper_results, provenance, report, run_stats

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
PAGES = (ROOT / "README.md", RESULTS / "README.md")

# Quoted figures whose rows are not committed: {quote: why}.
NOT_IN_FILES = {
    "3652.6 +- 573.5": "ten fresh episodes of each humanoid SAC seed's final checkpoint (python -m "
                       "stac_brax.evaluate), whose checkpoints are not committed",
    "3677.1 +- 585.4": "the same with sampled actions",
    "3552.0 +- 472.1": "ant STAC's abandoned vmapped attempt at 260,064 transitions (its rows are in git history)",
    "1972.7 +- 853.6": "ant SAC's abandoned vmapped attempt at 200,592 transitions (its rows are in git history)",
    "812.2 +- 144.2": "the same attempt's run average",
}

# Batches whose rows are not all covered by provenance records: {batch: what results/README.md says}.
NO_PROVENANCE = {
    "inverted_double_pendulum-stac": "predate `provenance.json`",
    "inverted_double_pendulum-sac": "predate `provenance.json`",
    "hopper-stac-300k": "the earliest batches predate it",
    "hopper-sac-300k": "the earliest batches predate it",
    "humanoid-stac-300k": "no record of its end",
}

NUMBER = r"[+-]?\d+(?:\.\d+)?"


def close(quoted: str, value: float) -> bool:
    """Whether ``value`` rounds to ``quoted`` at the precision it is quoted with."""
    decimals = len(quoted.split(".")[1]) if "." in quoted else 0
    return abs(float(quoted) - value) <= 0.5 * 10 ** -decimals * (1 + 1e-6) + 1e-9


class Batch:
    """One batch directory's runs and the figures computed from them."""

    def __init__(self, path: Path):
        self.path = path
        self.name = path.name
        self.runs = sorted(run_stats.find_runs([path]), key=lambda run: run.config["seed"])
        self.budget = self.runs[0].config["total_steps"]
        self.finals = [run.rows[-1]["eval_return"] for run in self.runs]
        self.averages = [float(np.mean([row["eval_return"] for row in run.rows])) for run in self.runs]
        self.value_errors = [float(np.mean([row["value_error"] for row in run.rows
                                            if row["env_steps"] > self.budget / 2])) for run in self.runs]
        steps, mean, _ = run_stats.curves(self.runs, "value_error")
        self.value_error_curve = mean[steps > self.budget / 2]
        self.value_error_end = float(np.mean([run.rows[-1]["value_error"] for run in self.runs]))

    def pairs(self):
        """(mean, std) of the final return and of the run average, over seeds."""
        return [(float(np.mean(v)), float(np.std(v))) for v in (self.finals, self.averages)]

    def per_seed_lists(self):
        return [self.finals, self.averages, self.value_errors]

    def value_error_ranges(self):
        """(low, high) per seed over the second half, and of the mean over seeds across its evaluations."""
        if not self.value_error_curve.size:  # a batch still training, not past half its budget
            return []
        return [(min(self.value_errors), max(self.value_errors)),
                (float(self.value_error_curve.min()), float(self.value_error_curve.max()))]


@lru_cache(maxsize=None)
def batches() -> dict:
    found = {}
    for parent in (RESULTS / "runs", RESULTS / "diagnostics"):
        for path in sorted(p for p in parent.iterdir() if p.is_dir()):
            if any(path.glob("metrics.csv")) or any(path.glob("*/metrics.csv")):  # a batch just started has none
                found[f"{parent.name}/{path.name}"] = Batch(path)
    return found


def page_paragraphs(page: Path):
    """(section heading, paragraph) for every paragraph of ``page``, code blocks left out."""
    heading, lines, out, in_code = "", [], [], False
    for line in page.read_text().splitlines() + [""]:
        if line.startswith("```"):
            in_code = not in_code
            continue
        if in_code:
            continue
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        if not line.strip() or line.startswith("#") or line.startswith("|"):
            if lines:
                out.append((heading, " ".join(lines)))
            lines = []
            if line.startswith("|"):
                out.append((heading, line))
            continue
        lines.append(line.strip())
    return out


TASK_OF_HEADING = {"BipedalWalkerHardcore-v3": "BipedalWalkerHardcore-v3", "BipedalWalker-v3": "BipedalWalker-v3",
                   "Hopper": "hopper", "Walker2d": "walker2d", "HalfCheetah": "halfcheetah", "Humanoid": "humanoid",
                   "Ant": "ant", "InvertedDoublePendulum-v4": "InvertedDoublePendulum-v4",
                   "Inverted double pendulum": "inverted_double_pendulum"}


def task_batches(heading: str) -> list:
    """The batches of the task a section is about (every batch where the heading names none)."""
    for word, task in TASK_OF_HEADING.items():
        if heading.startswith(word) or f" {word}" in heading:
            return [b for key, b in batches().items() if b.name.startswith(task + "-")]
    return list(batches().values())


def test_every_batch_is_read():
    assert len(batches()) >= 24
    for batch in batches().values():
        assert batch.runs, batch.path


def test_every_plus_minus_figure_is_recomputed_from_the_files():
    figures = [pair for batch in batches().values() for pair in batch.pairs()]
    figures += [row[column] for table in (paper_results.FINAL_RETURN,) for row in table.values()
                for column in row]
    quoted_exceptions = set()
    checked = 0
    for page in PAGES:
        text = " ".join(paragraph for _, paragraph in page_paragraphs(page))
        for mean, std in re.findall(rf"({NUMBER}) \+- (\d+(?:\.\d+)?)", text):
            quote = f"{mean} +- {std}"
            if quote in NOT_IN_FILES:
                quoted_exceptions.add(quote)
                continue
            checked += 1
            assert any(close(mean, m) and close(std, s) for m, s in figures), \
                f"{page.relative_to(ROOT)} quotes {quote}: no batch's final return or run average, nor a paper figure"
    assert checked >= 100
    assert quoted_exceptions == set(NOT_IN_FILES), "NOT_IN_FILES lists a figure that no page quotes any more"


def test_every_list_of_per_seed_figures_is_a_batchs():
    pattern = re.compile(rf"(?<![\d.,])({NUMBER}\.\d|{NUMBER})((?:, {NUMBER}){{3}}),? and ({NUMBER})(?![\d,]|\.\d)"
                         rf"|(?<![\d.,])({NUMBER}\.\d)((?:, {NUMBER}\.\d){{4}})(?![\d,.])")
    checked = 0
    for page in PAGES:
        for heading, paragraph in page_paragraphs(page):
            for match in pattern.finditer(paragraph):
                quoted = re.findall(NUMBER, match.group(0))
                if not all("." in q for q in quoted):  # transitions, episode lengths, integer ranges
                    continue
                checked += 1
                candidates = [values for batch in task_batches(heading) for values in batch.per_seed_lists()
                              if len(values) == len(quoted)]
                assert any(all(close(q, v) for q, v in zip(quoted, values)) for values in candidates), \
                    f"{page.relative_to(ROOT)} ({heading}) lists {match.group(0)}: no batch's per-seed figures"
    assert checked >= 10


def test_every_value_error_after_150k_is_a_batchs():
    checked = 0
    for page in PAGES:
        for heading, paragraph in page_paragraphs(page):
            candidates = task_batches(heading)
            for sentence in re.split(r"(?<=[.;])\s+(?=[A-Z(])", paragraph):
                if "after 150k" not in sentence:
                    continue
                # "+23 on average after 150k", "averaging -11 after 150k": a batch's mean over seeds
                for quoted in re.findall(rf"({NUMBER}) on average after 150k|averaging ({NUMBER}) after 150k",
                                         sentence):
                    quoted = next(q for q in quoted if q)
                    checked += 1
                    assert any(close(quoted, float(np.mean(b.value_errors))) for b in candidates), \
                        f"{page.relative_to(ROOT)} ({heading}): value error {quoted} after 150k: {sentence}"
                # "-22.8 to +10.7 per seed", "(+17 to +100)": per seed, or the mean over seeds, low to high
                # (a range of other evaluations, "+2 to +64 after 20k", "from 25k to 65k", is not checked)
                for low, high in re.findall(rf"([+-]\d+(?:\.\d+)?) to ([+-]\d+(?:\.\d+)?)"
                                            r"(?![\d.])(?! (?:after (?!150k)|from |up to |between ))", sentence):
                    low, high = sorted((low, high), key=float)
                    checked += 1
                    assert any(close(low, lo) and close(high, hi) for b in candidates
                               for lo, hi in b.value_error_ranges()), \
                        f"{page.relative_to(ROOT)} ({heading}): value errors {low} to {high}: {sentence}"
                # "averaged after 150k: -39.6 and -92.1": one figure per seed
                for listed in re.findall(rf"after 150k: ({NUMBER}(?:(?:,| and) {NUMBER})*)(?![\d.])(?! to)", sentence):
                    quoted = re.findall(NUMBER, listed)
                    checked += 1
                    assert any(len(b.value_errors) == len(quoted) and
                               all(close(q, v) for q, v in zip(quoted, b.value_errors)) for b in candidates), \
                        f"{page.relative_to(ROOT)} ({heading}): value errors {listed}: {sentence}"
    assert checked >= 8


def markdown_tables(page: Path):
    """(heading, header cells, [row cells]) of every table of ``page``."""
    tables, heading, current = [], "", None
    for line in page.read_text().splitlines():
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if current is None:
                current = (heading, cells, [])
                tables.append(current)
            elif not set("".join(cells)) <= set("-: "):
                current[2].append(cells)
        else:
            current = None
    return tables


BETA_LABELS = {"auto": "beta_auto", "0": "beta0", "bandit": "beta_bandit"}


def test_the_adaptive_beta_tables_are_their_batches():
    checked = 0
    for heading, header, rows in markdown_tables(RESULTS / "README.md"):
        if header[:3] != ["beta", "final return", "run average"]:
            continue
        task = next(t for word, t in TASK_OF_HEADING.items() if heading.startswith(word))
        for row in rows:
            label = row[0].split(" ")[0]
            tag = "" if "(Table 5)" in row[0] else BETA_LABELS[label] + "-"
            batch = next(b for key, b in batches().items() if key.startswith("runs/")
                         and re.fullmatch(rf"{re.escape(task)}-stac-{tag}\d+k", b.name))
            for cell, (mean, std) in zip(row[1:3], batch.pairs()):
                quoted_mean, quoted_std = cell.split(" +- ")
                assert close(quoted_mean, mean) and close(quoted_std, std), (heading, row, batch.name)
            assert close(row[3], float(np.mean(batch.value_errors))), (heading, row, "value error, second half")
            assert close(row[4], batch.value_error_end), (heading, row, "value error at the end")
            checked += 1
    assert checked >= 10


def test_the_ant_diagnostic_table_is_its_runs():
    table = next(t for t in markdown_tables(RESULTS / "README.md") if t[1][:2] == ["engine", "seed"])
    heading, header, rows = table
    for row in rows:
        batch = batches()["runs/ant-stac-300k" if row[0] == "MJX" else "diagnostics/ant-bridge-stac"]
        run = next(r for r in batch.runs if r.config["seed"] == int(row[1]))
        steps = np.array([r["env_steps"] for r in run.rows])
        returns = np.array([r["eval_return"] for r in run.rows])
        for column, cell in zip(header[2:8], row[2:8]):  # the evaluation nearest each 50k
            assert close(cell, returns[np.argmin(abs(steps - 1000 * int(column[:-1])))]), (row, column)
        assert int(row[8].replace(",", "")) == steps[np.argmax(returns > 2000)], (row, header[8])
        assert close(row[9], returns[steps <= 200_592].mean()), (row, header[9])
        assert close(row[10], returns.mean()), (row, header[10])
        assert int(row[11].replace(",", "")) == steps[-1], (row, header[11])


def report_commands():
    """(run dirs, --out, --paper) of every ``python -m stac_brax.report`` command of results/README.md."""
    text = (RESULTS / "README.md").read_text()
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        command = shlex.split(block.replace("\\\n", " "))
        if command[:3] == ["python", "-m", "stac_brax.report"]:
            values = {command[command.index(flag) + 1] for flag in ("--out", "--cost") if flag in command}
            out = command[command.index("--out") + 1]
            yield [a for a in command[3:] if not a.startswith("--") and a not in values], out, "--paper" in command


def test_the_committed_reports_are_what_their_commands_write(monkeypatch):
    monkeypatch.chdir(ROOT)
    commands = list(report_commands())
    assert [out for _, out, _ in commands] == ["results/report", "results/report_beta"]
    for paths, out, paper in commands:
        runs = run_stats.find_runs(paths)
        kept, broken, short = run_stats.split_by_budget(runs)
        assert not broken and not short, (out, [run.path for run in broken + short])  # the report would leave them out
        cells = run_stats.group_runs(kept)
        figures = report.tables(cells, paper=paper)
        for key, stem, title, decimals in report.TABLES:
            if not figures[key]:
                assert not (Path(out) / f"{stem}.md").exists(), (out, stem)
                continue
            with open(Path(out) / f"{stem}.csv") as f:
                committed = {(row["env"], row["setting"]): row for row in csv.DictReader(f)}
            recomputed = {(env, label): figure for env, row in figures[key].items() for label, figure in row.items()}
            assert set(committed) == set(recomputed), (out, stem)
            for cell, figure in recomputed.items():
                assert close(committed[cell]["mean"], figure.mean), (out, stem, cell)
                assert committed[cell]["std"] == "" if figure.std is None else close(committed[cell]["std"], figure.std)
            assert (Path(out) / f"{stem}.md").read_text() == report.table_markdown(figures[key], title, decimals)
        diffs = report.differences(cells, figures)
        assert diffs["final"], out  # every report sets its settings beside Table 5's STAC
        assert (Path(out) / "differences.md").read_text() == report.differences_markdown(diffs), out
        assert (Path(out) / "differences.csv").read_text().splitlines() == report.differences_csv(diffs).splitlines()
        assert (Path(out) / "provenance.txt").read_text() == report.provenance_text(paths) + "\n", out


def test_the_value_error_and_difference_statements_are_the_reports():
    # results/README.md: SAC's value error above STAC's on eight of nine tasks (not Hardcore), above zero
    # on seven, STAC's below zero on six; STAC's run average ahead by more than 2 SE on seven.
    def read(name):
        with open(RESULTS / "report" / name) as f:
            return list(csv.DictReader(f))

    error = defaultdict(dict)
    for row in read("value_error_second_half.csv"):
        error[row["env"]][row["setting"]] = float(row["mean"])
    error = {env: e for env, e in error.items() if {"SAC", "STAC"} <= set(e)}  # the tasks with both
    assert len(error) == 9
    assert {env for env, e in error.items() if e["SAC"] <= e["STAC"]} == {"BipedalWalkerHardcore-v3"}
    assert {env for env, e in error.items() if e["SAC"] <= 0} == {"gym:Humanoid-v4", "inverted_double_pendulum"}
    assert {env for env, e in error.items() if e["STAC"] > 0} == {"walker2d", "halfcheetah", "BipedalWalkerHardcore-v3"}
    assert sorted(error, key=lambda env: error[env]["SAC"])[-3:] == ["halfcheetah", "walker2d",
                                                                    "gym:InvertedDoublePendulum-v4"]
    gaps = [float(row["gap"]) for row in read("differences.csv") if row["table"] == "average"]
    assert len(gaps) == 9 and sum(gap < -2 for gap in gaps) == 7


@pytest.mark.parametrize("key", sorted(k for k in batches() if k.startswith("runs/")))
def test_a_batchs_seeds_share_a_config_reach_the_budget_and_have_provenance(key):
    batch = batches()[key]
    # the fields that say how a seed was run, not what it trained (the report's, too)
    configs = [{k: v for k, v in run.config.items() if k not in run_stats._NOT_SETTINGS} for run in batch.runs]
    assert all(c == configs[0] for c in configs), f"{key}: its seeds' configs differ beyond the seed"
    if not (batch.path / "summary.json").is_file():  # still training: its seeds so far
        return
    assert len(batch.runs) == 5, key
    for run in batch.runs:
        assert run.rows[-1]["env_steps"] >= batch.budget, f"{run.path} stops at {run.rows[-1]['env_steps']}"
    if batch.name in NO_PROVENANCE:
        assert NO_PROVENANCE[batch.name] in (RESULTS / "README.md").read_text()
        return
    for run in batch.runs:
        segments = provenance.read(run.path) or provenance.read(batch.path)
        assert segments and segments[0]["first_transition"] == 0, run.path
        for before, after in zip(segments, segments[1:]):
            assert after["first_transition"] <= before["last_transition"], (run.path, before, after)
        assert segments[-1]["last_transition"] >= run.rows[-1]["env_steps"], \
            f"{run.path}: its record ends at {segments[-1]['last_transition']}, its rows at {run.rows[-1]['env_steps']}"


def test_the_recomputation_catches_a_wrong_figure():
    assert close("5005", 5004.9) and close("-101.2", -101.2) and close("200", 199.9)
    assert not close("5004.8", 5004.9) and not close("-91", -101.2) and not close("+23", 24.0)
