"""The report's tables over hand-made run directories: seeds grouped into cells,
and the paper's own figures beside each algorithm with ``--paper``."""

from __future__ import annotations

import numpy as np
import pytest

from stac_brax import figures, paper_results, report, run_io, run_stats
from stac_brax.config import Config


def make_run(path, returns, **config):
    """A run directory as train.py leaves it: config.json (resolved from the preset), and a metrics.csv
    with one row per eval, every 1000 transitions (by default up to its budget, total_steps)."""
    path.mkdir(parents=True)
    config.setdefault("total_steps", 1000 * len(returns))
    run_io.write_json(path / "config.json", Config(**config).resolved().to_dict())
    rows = [{"env_steps": 1000 * (i + 1), "eval_return": float(r), "value_error": 0.5 * i}
            for i, r in enumerate(returns)]
    run_io.write_metrics_csv(path / "metrics.csv", rows)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for seed, returns in enumerate([(10, 30), (20, 50)]):
        make_run(root / f"hopper-sac-{seed}", returns, env="hopper", algo="sac", seed=seed)
        make_run(root / f"hopper-stac-{seed}", [r + 100 for r in returns], env="hopper", algo="stac", seed=seed)
    make_run(root / "hopper-droq", (5, 6), env="hopper", algo="droq", utd=5)
    make_run(root / "hopper-redq", (7, 8), env="hopper", algo="redq")
    make_run(root / "pendulum-sac", (1, 2), env="inverted_pendulum", algo="sac")  # not one of the paper's tasks
    return root


def csv_rows(path):
    lines = path.read_text().splitlines()
    assert lines[0] == "env,setting,mean,std,seeds"
    return {tuple(line.split(",")[:2]): line.split(",")[2:] for line in lines[1:]}


def test_tables_group_seeds_and_leave_the_paper_out_by_default(runs, tmp_path):
    report.write_report([runs], tmp_path)
    final = csv_rows(tmp_path / "table1_final_return.csv")
    assert set(final) == {("hopper", "SAC"), ("hopper", "STAC"), ("hopper", "DROQ"), ("hopper", "REDQ"),
                          ("inverted_pendulum", "SAC")}
    assert final["hopper", "SAC"] == [f"{np.mean([30, 50]):.4f}", f"{np.std([30, 50]):.4f}", "2"]
    average = csv_rows(tmp_path / "table2_mean_return.csv")
    assert average["hopper", "STAC"] == [f"{np.mean([120, 135]):.4f}", f"{np.std([120, 135]):.4f}", "2"]
    assert "paper" not in (tmp_path / "table1_final_return.md").read_text()


def test_paper_figures_beside_each_algorithm_of_the_papers_tasks(runs, tmp_path):
    assert report.main([str(runs), "--out", str(tmp_path), "--paper"]) == 0
    final = csv_rows(tmp_path / "table1_final_return.csv")
    # Hopper-v4 in Table 1: SAC 1675 +- 1113, STAC 2649 +- 1059, DroQ at G = 5 1568 +- 976.
    assert final["hopper", "SAC (paper)"] == ["1675.0000", "1113.0000", "5"]
    assert final["hopper", "STAC (paper)"] == ["2649.0000", "1059.0000", "5"]
    assert final["hopper", "DROQ G=5 (paper)"] == ["1568.0000", "976.0000", "5"]
    # REDQ is not in the paper's tables, and inverted_pendulum is not one of its tasks.
    assert {setting for env, setting in final if "paper" in setting} == {
        "SAC (paper)", "STAC (paper)", "DROQ G=5 (paper)"}
    assert not any(env == "inverted_pendulum" and "paper" in setting for env, setting in final)
    # Table 2 gives means only: no std.
    average = csv_rows(tmp_path / "table2_mean_return.csv")
    assert average["hopper", "SAC (paper)"] == ["1029.8800", "", "5"]
    assert average["hopper", "STAC (paper)"] == ["1956.8000", "", "5"]
    markdown = (tmp_path / "table1_final_return.md").read_text()
    assert "| hopper |" in markdown and "2649 +- 1059 (n=5)" in markdown
    assert "1029.88 (n=5)" in (tmp_path / "table2_mean_return.md").read_text()


@pytest.mark.parametrize("env, task", [("hopper", "Hopper-v4"), ("gym:Hopper-v4", "Hopper-v4"),
                                       ("brax:walker2d", "Walker2d-v4"), ("humanoid_fast", "Humanoid-v4"),
                                       ("inverted_pendulum", None)])
def test_env_names_map_to_the_papers_tasks(env, task):
    assert paper_results.task_id(env) == task


def test_provenance_is_printed_and_differing_commits_are_noted(tmp_path, capsys):
    def segment(commit, first, last):
        return {"commit": commit, "dirty": False, "first_transition": first, "last_transition": last,
                "versions": {"jax": "0.10.2", "mujoco": "4.0.1", "mujoco-mjx": "3.17.0", "brax": "0.14.2"},
                "cpu": "Some CPU", "cores": 2}

    a = make_run(tmp_path / "hopper-stac", (1, 2), env="hopper", algo="stac")
    b = make_run(tmp_path / "hopper-sac", (1, 2), env="hopper", algo="sac")
    run_io.write_json(a / "provenance.json", {"segments": [segment("a" * 40, 0, 1000), segment("b" * 40, 1000, 2000)]})
    run_io.write_json(b / "provenance.json", {"segments": [segment("a" * 40, 0, 2000)]})
    assert report.main([str(a), str(b), "--out", str(tmp_path / "report")]) == 0
    out = capsys.readouterr().out
    assert "transitions 0-1000: commit aaaaaaaaaaaa; jax 0.10.2, mujoco 4.0.1" in out
    assert "transitions 1000-2000: commit bbbbbbbbbbbb" in out
    assert "note: these runs come from 2 different commits" in out
    assert "different commits" in (tmp_path / "report" / "provenance.txt").read_text()
    # a seed of a batch trained in its own process: listed under the batch with its own commit
    batch = tmp_path / "humanoid-stac"
    make_run(batch / "seed0", (1, 2), env="hopper", algo="stac")
    make_run(batch / "seed1", (1, 2), env="hopper", algo="stac")
    run_io.write_json(batch / "provenance.json", {"segments": [segment("a" * 40, 0, 2000)]})
    run_io.write_json(batch / "seed1" / "provenance.json", {"segments": [segment("c" * 40, 0, 2000)]})
    text = report.provenance_text([batch])
    line = "transitions {}: commit {}; jax 0.10.2, mujoco 4.0.1, mujoco-mjx 3.17.0, brax 0.14.2; Some CPU x2"
    assert text.splitlines() == [f"{batch}:", "  seed0, trained in the batch's process:",
                                 "    " + line.format("0-2000", "a" * 12), "  seed1, trained in its own process:",
                                 "    " + line.format("0-2000", "c" * 12), "note: these runs come from 2 different commits"]
    # the batch's record ends before its rows: the rest is said to be unrecorded, not invented
    run_io.write_json(batch / "provenance.json", {"segments": [segment("a" * 40, 0, 1000)]})
    assert "    transitions 1000-2000: not recorded (the rows reach 2000;" in report.provenance_text([batch])
    # every seed has its own record: the batch's own is an abandoned attempt, whose commit is not the rows'
    run_io.write_json(batch / "seed0" / "provenance.json", {"segments": [segment("c" * 40, 0, 2000)]})
    assert report.provenance_text([batch]).splitlines() == [
        f"{batch}:", "  an earlier attempt at the whole batch (abandoned: its rows were replaced by the runs' own, below):",
        "    " + line.format("0-1000", "a" * 12), "  seed0, trained in its own process:",
        "    " + line.format("0-2000", "c" * 12), "  seed1, trained in its own process:",
        "    " + line.format("0-2000", "c" * 12)]


def test_paper_report_draws_the_normalised_summary_of_the_papers_tasks(runs, tmp_path):
    written = report.write_report([runs], tmp_path / "report", paper=True)
    assert tmp_path / "report" / "summary_normalised.png" in written
    assert (tmp_path / "report" / "summary_normalised.png").stat().st_size > 0
    assert not (tmp_path / "plain" / "summary_normalised.png").exists()
    assert tmp_path / "plain" / "summary_normalised.png" not in report.write_report([runs], tmp_path / "plain")


def test_the_summary_labels_an_algorithm_whose_first_task_lacks_it(tmp_path):
    # halfcheetah (first in order) has STAC only; hopper has both: SAC must still be in the legend.
    runs = [make_run(tmp_path / "halfcheetah-stac", (1, 2), env="halfcheetah", algo="stac"),
            make_run(tmp_path / "hopper-stac", (1, 2), env="hopper", algo="stac"),
            make_run(tmp_path / "hopper-sac", (1, 2), env="hopper", algo="sac")]
    cells = run_stats.group_runs(run_stats.find_runs(runs))
    labels = figures.plot_summary(cells, tmp_path / "summary.png")
    assert sorted(labels) == ["SAC", "SAC (paper)", "STAC", "STAC (paper)"]
    assert figures.plot_summary({}, tmp_path / "none.png") == []


def test_the_summary_has_a_run_average_panel_for_the_task_table_1_lacks(tmp_path):
    # Table 1's BipedalWalker-v3 row does not read whole: that task is in the run-average panel only.
    runs = [make_run(tmp_path / "bw-stac", (1, 3), env="BipedalWalker-v3", algo="stac"),
            make_run(tmp_path / "hopper-stac", (1, 2), env="hopper", algo="stac")]
    cells = run_stats.group_runs(run_stats.find_runs(runs))
    panels = {title: [env for env, _ in tasks] for title, _, tasks in figures.summary_panels(cells)}
    assert panels == {"final return": ["hopper"], "run average": ["BipedalWalker-v3", "hopper"]}
    title, value_of, tasks = figures.summary_panels(cells)[1]
    assert dict(tasks)["BipedalWalker-v3"]["STAC"] == 229.16 and dict(tasks)["hopper"]["SAC"] == 1029.88
    assert value_of(cells["hopper"]["STAC"][0]) == pytest.approx(1.5)  # the mean of its rows' returns
    assert figures.plot_summary(cells, tmp_path / "summary.png") == ["STAC", "STAC (paper)"]
    assert figures.summary_panels({}) == []


def test_runs_spread_over_workers_are_not_a_setting_of_their_own(tmp_path):
    runs = [make_run(tmp_path / "one", (1, 2), env="hopper", algo="stac", beta=0.5, workers="1"),
            make_run(tmp_path / "two", (1, 2), env="hopper", algo="stac", beta=0.5, workers="2"),
            make_run(tmp_path / "auto", (1, 2), env="hopper", algo="stac", beta="auto", workers="2")]
    assert sorted(run_stats.group_runs(run_stats.find_runs(runs))["hopper"]) == ["STAC beta=0.5", "STAC beta=auto"]


def test_figures_of_a_bridge_env_have_portable_file_names(tmp_path):
    run = make_run(tmp_path / "runs" / "idp", (1, 2), env="gym:InvertedDoublePendulum-v4", algo="stac")
    written = {p.name for p in report.write_report([run], tmp_path / "report", paper=True)}
    assert {"returns_gym_InvertedDoublePendulum-v4.png", "value_error_gym_InvertedDoublePendulum-v4.png",
            "summary_normalised.png"} <= written
    assert not any(":" in name for name in written)


def test_the_efficiency_figure_sets_final_return_against_cost_per_update(runs, tmp_path, capsys):
    cost = tmp_path / "cost.csv"
    cost.write_text("column,# critic network,ms / update\nSTAC,1,3.86\nSAC,2,5.52\nTQC,5,19.13\n")
    assert figures.read_costs(cost) == {(None, "STAC"): 3.86, (None, "SAC"): 5.52, (None, "TQC"): 19.13}
    cells = run_stats.group_runs(run_stats.find_runs([runs]))
    assert "hopper" in figures.plot_efficiency(cells, figures.read_costs(cost), tmp_path / "e.png")
    assert (tmp_path / "e.png").stat().st_size > 0
    assert figures.plot_efficiency(cells, {(None, "TQC"): 19.13}, tmp_path / "none.png") == []  # no run has a cost
    # compute_table.py --env A B --csv: a row per env; a task without rows of its own has no panel
    per_env = tmp_path / "per_env.csv"
    per_env.write_text("env,column,# critic network,ms / update\nhopper,STAC,1,4.5\nhopper,SAC,2,5.5\n"
                       "walker2d,STAC,1,3.9\n")
    costs = figures.read_costs(per_env)
    assert figures.cost_of(costs, "hopper", "STAC") == 4.5 and figures.cost_of(costs, "walker2d", "STAC") == 3.9
    assert figures.cost_of(costs, "walker2d", "SAC") is None
    assert figures.cost_of(figures.read_costs(cost), "walker2d", "SAC") == 5.52  # a row for every env
    assert figures.plot_efficiency(cells, costs, tmp_path / "e2.png") == ["hopper"]
    # a point's cost is per transition: DroQ at G = 5 (the fixture's utd=5 run) pays five updates
    [(env, points)] = figures.efficiency_points(cells, {(None, "DROQ G=5"): 2.0})
    assert env == "hopper" and points == [("DROQ G=5", 10.0, 6.0, 0.0, 1)]
    assert not (tmp_path / "none.png").exists()
    assert report.main([str(runs), "--out", str(tmp_path / "r"), "--cost", str(cost)]) == 0
    assert (tmp_path / "r" / "efficiency.png").is_file()
    (tmp_path / "bad.csv").write_text("algo,ms\nSTAC,1\n")
    assert report.main([str(runs), "--out", str(tmp_path / "r"), "--cost", str(tmp_path / "bad.csv")]) == 2
    assert "not a cost table" in capsys.readouterr().err


def test_second_half_tables_average_the_evaluations_past_half_of_each_runs_budget(tmp_path):
    # value_error 0.5 * i at 1000 * (i + 1) transitions: past 2000 of a 4000 budget, rows 2 and 3.
    runs = [make_run(tmp_path / f"s{seed}", (1, 2, 3, 4), env="hopper", algo="stac", seed=seed, total_steps=4000)
            for seed in (0, 1)]
    short = make_run(tmp_path / "short", (1,), env="hopper", algo="sac", total_steps=4000)  # not past half yet
    cells = run_stats.group_runs(run_stats.find_runs(runs + [short]))
    assert run_stats.second_half_mean(cells["hopper"]["STAC"][0], "value_error") == pytest.approx(1.25)
    both = report.tables(cells)
    assert both["value_error"] == {"hopper": {"STAC": run_stats.Figure(1.25, 0.0, 2)}}
    assert both["beta"] == {}  # no run logs beta
    written = {p.name for p in report.write_report(runs + [short], tmp_path / "report", unfinished=True)}
    assert {"value_error_second_half.md", "value_error_second_half.csv"} <= written
    assert "beta_second_half.md" not in written  # a table without a cell is not written
    text = (tmp_path / "report" / "value_error_second_half.md").read_text()
    assert "| env | STAC |" in text and "| hopper | 1.2 +- 0.0 (n=2) |" in text  # SAC: none yet


def test_runs_short_of_their_budget_are_left_out_and_named(tmp_path, capsys):
    # Seed 1 is still training (2000 of 4000 transitions): its last evaluation is not a final return.
    done = make_run(tmp_path / "b" / "seed0", (10, 20, 30, 40), env="hopper", algo="tqc", seed=0)
    make_run(tmp_path / "b" / "seed1", (500, 900), env="hopper", algo="tqc", seed=1, total_steps=4000)
    assert report.main([str(tmp_path / "b"), "--out", str(tmp_path / "r")]) == 0
    assert csv_rows(tmp_path / "r" / "table1_final_return.csv")["hopper", "TQC"] == ["40.0000", "0.0000", "1"]
    note = f"Short of their budget, left out: {tmp_path / 'b' / 'seed1'} (2,000 of 4,000 transitions)."
    for name in ("table1_final_return.md", "table2_mean_return.md", "value_error_second_half.md"):
        assert note in (tmp_path / "r" / name).read_text()
    assert note in capsys.readouterr().out
    assert report.main([str(tmp_path / "b"), "--out", str(tmp_path / "u"), "--unfinished"]) == 0
    assert csv_rows(tmp_path / "u" / "table1_final_return.csv")["hopper", "TQC"] == ["470.0000", "430.0000", "2"]
    assert "Short of their budget, kept as they stand:" in (tmp_path / "u" / "table1_final_return.md").read_text()
    # Nothing at budget: an error that names the runs and the way to report them anyway.
    assert report.main([str(tmp_path / "b" / "seed1"), "--out", str(tmp_path / "n")]) == 2
    err = capsys.readouterr().err
    assert "no run to report" in err and "seed1 (2,000 of 4,000" in err and "--unfinished" in err
    assert done.is_dir()


def test_runs_that_diverged_are_left_out_even_with_unfinished(tmp_path, capsys):
    make_run(tmp_path / "b" / "seed0", (10, 20, 30, 40), env="hopper", algo="sac", seed=0)
    # One run's own summary says it diverged (a single run, or a batch's run); another is only in its
    # batch's list (a --workers batch whose worker wrote no summary).
    own = make_run(tmp_path / "b" / "seed1", (7, 8), env="hopper", algo="sac", seed=1, total_steps=4000)
    run_io.write_json(own / "summary.json", {"env_steps": 2000, "diverged": "non-finite critic loss before 3000"})
    listed = make_run(tmp_path / "b" / "seed2", (9,), env="hopper", algo="sac", seed=2, total_steps=4000)
    run_io.write_json(tmp_path / "b" / "summary.json", {"runs": 3, "diverged": ["seed2"], "per_run": []})
    runs = run_stats.find_runs([tmp_path / "b"])
    assert [run_stats.diverged(r) for r in runs] == [None, "non-finite critic loss before 3000", "diverged"]
    kept, broken, short = run_stats.split_by_budget(runs, unfinished=True)
    assert [r.path for r in kept] == [tmp_path / "b" / "seed0"] and short == []
    assert [r.path for r in broken] == [own, listed]
    assert report.main([str(tmp_path / "b"), "--out", str(tmp_path / "r"), "--unfinished"]) == 0
    assert csv_rows(tmp_path / "r" / "table1_final_return.csv")["hopper", "SAC"] == ["40.0000", "0.0000", "1"]
    text = (tmp_path / "r" / "table1_final_return.md").read_text()
    assert (f"Diverged, left out: {own} (last evaluation at 2,000 transitions: non-finite critic loss before 3000), "
            f"{listed} (last evaluation at 1,000 transitions: diverged).") in text
    assert "Short of their budget" not in text
    # Every run diverged: no report, and the error says why.
    assert report.main([str(own), "--out", str(tmp_path / "n")]) == 2
    assert "no run to report: Diverged, left out:" in capsys.readouterr().err


def test_a_report_of_runs_without_an_evaluation_says_so(tmp_path, capsys):
    run = make_run(tmp_path / "early", (), env="hopper", algo="sac", total_steps=4000)  # stopped before its first
    (run / "metrics.csv").write_text("env_steps,eval_return\n")  # as its logger leaves it: a header, no row
    assert report.main([str(run), "--out", str(tmp_path / "r")]) == 2
    assert f"no run under {run} has an evaluation yet" in capsys.readouterr().err


def test_beta_is_traced_by_its_rules_column(tmp_path):
    def run_logging(name, seed, **columns):
        path = make_run(tmp_path / name, (1, 2), env="hopper", algo="stac", seed=seed, total_steps=2000,
                        beta="auto" if "beta_expected" not in columns else "bandit")
        rows = run_io.read_metrics_csv(path / "metrics.csv")
        run_io.write_metrics_csv(path / "metrics.csv", [dict(row, **{k: v[i] for k, v in columns.items()})
                                                        for i, row in enumerate(rows)])
        return path

    paths = [run_logging("auto0", 0, beta=(0.5, 0.3)), run_logging("auto1", 1, beta=(0.5, 0.1)),
             run_logging("bandit", 0, beta=(1.0, 0.0), beta_expected=(0.5, 0.4))]
    cells = run_stats.group_runs(run_stats.find_runs(paths))
    assert run_stats.beta_column(cells["hopper"]["STAC beta=auto"]) == "beta"
    assert run_stats.beta_column(cells["hopper"]["STAC beta=bandit"]) == "beta_expected"
    beta = report.tables(cells)["beta"]["hopper"]
    assert beta["STAC beta=auto"].mean == pytest.approx(0.2) and beta["STAC beta=bandit"].mean == pytest.approx(0.4)
    written = {p.name for p in report.write_report(paths, tmp_path / "report")}
    assert {"beta_hopper.png", "beta_second_half.md"} <= written
    assert "| hopper | 0.20 +- 0.10 (n=2) | 0.40 +- 0.00 (n=1) |" in (tmp_path / "report" / "beta_second_half.md").read_text()


def test_differences_are_against_table_5s_stac_in_standard_errors_of_the_difference(tmp_path):
    # hopper's Table 5 STAC: beta 0.5, dropout 0.005. Final returns 10, 30 against 20, 60.
    paths = [make_run(tmp_path / f"tuned{seed}", (0, r), env="hopper", algo="stac", seed=seed, beta=0.5)
             for seed, r in enumerate((10, 30))]
    paths += [make_run(tmp_path / f"auto{seed}", (0, r), env="hopper", algo="stac", seed=seed, beta="auto")
              for seed, r in enumerate((20, 60))]
    paths += [make_run(tmp_path / "sac", (0, 5), env="hopper", algo="sac")]
    cells = run_stats.group_runs(run_stats.find_runs(paths))
    assert report.reference_setting("hopper", cells["hopper"]) == "STAC beta=0.5"
    diffs = report.differences(cells, report.tables(cells))
    auto = diffs["final"]["hopper"]["STAC beta=auto"]
    error = np.sqrt(np.std([20, 60]) ** 2 / 2 + np.std([10, 30]) ** 2 / 2)
    assert auto.against == "STAC beta=0.5"
    assert auto.difference == pytest.approx(20) and auto.standard_error == pytest.approx(error)
    assert auto.gap == pytest.approx(20 / error)
    assert diffs["average"]["hopper"]["STAC beta=auto"].difference == pytest.approx(10)
    assert set(diffs["final"]["hopper"]) == {"STAC beta=auto", "SAC"}
    assert report.Difference("x", 0.0, 0.0).gap == 0.0 and report.Difference("x", -1.0, 0.0).gap == -np.inf
    text = report.differences_markdown(diffs)
    assert f"| hopper | STAC beta=auto | STAC beta=0.5 | +20.0 | {error:.1f} | {20 / error:+.2f} |" in text
    # no Table 5 STAC among the runs (another beta only), or not one of the paper's tasks: no differences
    other = [make_run(tmp_path / "b1", (1, 2), env="hopper", algo="stac", beta=1.0),
             make_run(tmp_path / "p", (1, 2), env="inverted_pendulum", algo="stac")]
    cells = run_stats.group_runs(run_stats.find_runs(other))
    assert report.differences(cells, report.tables(cells)) == {"final": {}, "average": {}}
    assert "differences.md" not in {p.name for p in report.write_report(other, tmp_path / "none")}
