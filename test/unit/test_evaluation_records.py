"""Method registry, Table I data, episode specs and seeds, the resumable store, tables and the graph check."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from underground_ros.core.control.factory import CONTROLLERS
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.consistency import compare_metrics, spread_selection
from underground_ros.core.evaluation.methods import METHODS, PAPER_METHODS, SUITES, get_method, get_suite
from underground_ros.core.evaluation.paper import TABLE_I, paper_figures
from underground_ros.core.evaluation.spec import EpisodeSpec, RunSettings, episode_seed, plan_episodes
from underground_ros.core.evaluation.store import ResultStore
from underground_ros.core.evaluation.tables import (
    build_cells,
    csv_table,
    markdown_table,
    rows_json,
    wall_time_markdown,
    wall_time_rows,
    write_tables,
)


def test_registry_maps_the_paper_methods_to_factory_names_and_keeps_the_variants():
    assert PAPER_METHODS == ("al-ilqr", "mppi", "flowmppi", "combined")
    assert [METHODS[name].controller for name in PAPER_METHODS] == ["safety", "mppi", "flowmppi", "combined"]
    assert all(METHODS[name].controller in CONTROLLERS for name in PAPER_METHODS)
    assert {"combined-calibrated", "combined-checked"} <= set(METHODS)
    assert SUITES["small"].worlds == ("block", "pillars") and SUITES["small"].trained_on == "block"
    assert SUITES["large"].worlds == ("tunnels", "chamber") and SUITES["large"].in_distribution("tunnels")
    assert [suite.name for suite in get_suite("all")] == ["small", "large"]
    with pytest.raises(InputError, match="unknown method"):
        get_method("pid")
    with pytest.raises(InputError, match="unknown suite"):
        get_suite("medium")


def test_table_i_is_complete_and_transcribed():
    assert len(TABLE_I) == 16
    assert paper_figures("al-ilqr", "block").t_done_s == 40.32
    assert paper_figures("flowmppi", "pillars").sr == 71
    assert paper_figures("combined", "chamber").mean_thrust_n == 4.22
    assert paper_figures("mppi", "tunnels").path_length_m == 91.97
    assert paper_figures("combined-checked", "block") is None


def test_episode_seeds_are_fixed_hashes_of_world_task_method_and_base():
    # Pinned: a change would silently make stored runs unresumable.
    assert episode_seed("block", 0, "mppi", 0) == 1706136573
    assert episode_seed("chamber", 99, "combined", 7) == 1380231361
    seeds = {episode_seed(world, task, method, base)
             for world in ("block", "pillars") for task in range(5) for method in ("mppi", "flowmppi") for base in (0, 1)}
    assert len(seeds) == 40 and all(0 <= seed < 2**31 for seed in seeds)


def test_plan_runs_task_by_task_across_cells():
    specs = plan_episodes(get_suite("small"), ["mppi", "al-ilqr", "mppi"], 3, RunSettings(time_limit_s=20.0))
    assert len(specs) == 3 * 2 * 2
    assert [spec.task for spec in specs[:4]] == [0, 0, 0, 0]
    assert {spec.cell for spec in specs[:4]} == {("mppi", "block"), ("al-ilqr", "block"), ("mppi", "pillars"),
                                                 ("al-ilqr", "pillars")}
    first = specs[0]
    assert first.controller == "mppi" and first.seed == episode_seed("block", 0, "mppi", 0)
    assert first.time_limit_s == 20.0 and EpisodeSpec.from_dict(first.as_dict()) == first
    with pytest.raises(InputError):
        plan_episodes(get_suite("small"), ["mppi"], 0, RunSettings())
    with pytest.raises(InputError):
        RunSettings(time_limit_s=0.0)


def _record(spec: EpisodeSpec, success: bool = True, t: float = 30.0) -> dict:
    return {"spec": spec.as_dict(), "wall_s": 1.0,
            "metrics": {"success": success, "collision": not success, "outcome": "succeeded" if success else "collided",
                        "t_done_s": t if success else None, "mean_speed": 2.0, "path_length_m": 40.0,
                        "mean_thrust_n": 2.5, "steps": 100, "mode_fractions": {"mppi": 1.0}}}


def test_store_resumes_and_survives_a_line_cut_short(tmp_path):
    specs = plan_episodes(get_suite("small"), ["mppi"], 3, RunSettings())[:3]
    store = ResultStore(tmp_path)
    store.append(_record(specs[0]))
    store.append(_record(specs[1], success=False))
    with pytest.raises(ValueError):
        store.append({"spec": specs[2].as_dict(), "error": "boom"})
    # An interrupted write leaves half a line at the end.
    with store.path.open("a") as handle:
        handle.write(json.dumps({"format": 1, **_record(specs[2])})[:40])
    reopened = ResultStore(tmp_path)
    assert len(reopened) == 2 and reopened.missing(specs) == specs[2:]
    assert reopened.get(specs[1])["metrics"]["success"] is False
    reopened.append(_record(specs[2]))
    assert ResultStore(tmp_path).missing(specs) == []
    # Records flown with other settings are not reused.
    other = plan_episodes(get_suite("small"), ["mppi"], 3, RunSettings(time_limit_s=20.0))[:3]
    assert ResultStore(tmp_path).missing(other) == other


def _cells(with_missing: bool = True):
    suites = get_suite("small")
    rng = np.random.default_rng(0)
    metrics = {("mppi", world): [_record(spec, success=bool(rng.random() < 0.8), t=float(rng.uniform(20, 40)))["metrics"]
                                 for spec in plan_episodes(suites, ["mppi"], 10, RunSettings()) if spec.world == world]
               for world in ("block", "pillars")}
    methods = ["mppi", "flowmppi"] if with_missing else ["mppi"]
    return build_cells(suites, methods, metrics, {"flowmppi": "not available: no model"}, resamples=200)


def test_tables_show_ours_with_intervals_beside_the_paper(tmp_path):
    cells = _cells()
    rows = rows_json(cells)
    assert [(row["method"], row["world"]) for row in rows] == [("mppi", "block"), ("mppi", "pillars")]
    row = rows[0]
    for key in ("method", "world", "suite", "episodes", "sr", "sr_ci", "t_done_s", "mean_speed", "path_length_m",
                "mean_thrust_n"):
        assert key in row
    assert row["episodes"] == 10 and row["in_distribution"] and row["paper"]["sr"] == 98
    assert row["sr_ci"][0] <= row["sr"] <= row["sr_ci"][1]
    assert rows_json(cells) == rows  # the bootstrap is seeded per cell

    text = markdown_table(cells)
    assert "| *MPPI (paper)* | *100* | *98* | *34.58* |" in text
    assert "flowmppi: not run (not available: no model)" in text and "*FlowMPPI (paper)*" in text
    # Failures split per cell: every failure of these records is a collision.
    failed = {world: 10 - next(r["successes"] for r in rows if r["world"] == world) for world in ("block", "pillars")}
    assert failed["block"] > 0 and f"| MPPI | {failed['block']} | 0 |  | {failed['pillars']} | 0 |  |" in text
    assert "| FlowMPPI | — | — |  | — | — |  |" in text

    table = list(csv.DictReader(io.StringIO(csv_table(cells, SUITES["small"]))))
    assert [(line["method"], line["source"]) for line in table] == [("mppi", "ours"), ("mppi", "paper"),
                                                                    ("flowmppi", "ours"), ("flowmppi", "paper")]
    assert float(table[0]["block_sr"]) == pytest.approx(row["sr"]) and table[1]["pillars_t_done_s"] == "37.1"
    assert table[2]["block_n"] == "0" and table[2]["block_sr"] == ""

    files = write_tables(cells, tmp_path, extra={"errors": {"flowmppi": "x"}})
    assert sorted(path.name for path in files) == ["table.json", "table.md", "table_small.csv"]
    assert json.loads((tmp_path / "table.json").read_text())["rows"] == json.loads(json.dumps(rows))


def test_plots_are_written(tmp_path):
    from underground_ros.core.evaluation.plots import write_plots

    paths = write_plots(_cells(), tmp_path)
    assert [path.name for path in paths] == ["sr_vs_t_done.png", "completion_times.png"]
    assert all(path.read_bytes()[:4] == b"\x89PNG" for path in paths)


def test_graph_metrics_must_match_within_tolerance():
    ours = {"success": True, "collision": False, "t_done_s": 30.0, "mean_speed": 2.0, "path_length_m": 40.0,
            "mean_thrust_n": 2.5}
    assert compare_metrics(ours, {**ours, "path_length_m": 40.01, "extra": 1}) == {}
    assert compare_metrics(ours, {**ours, "path_length_m": 41.0}) == {"path_length_m": (40.0, 41.0)}
    assert compare_metrics(ours, {**ours, "success": False, "t_done_s": None}).keys() == {"success", "t_done_s"}
    assert "mean_speed" in compare_metrics(ours, {key: value for key, value in ours.items() if key != "mean_speed"})


def test_graph_check_spreads_over_the_cells():
    specs = plan_episodes(get_suite("small"), ["mppi", "al-ilqr"], 3, RunSettings())
    chosen = spread_selection(specs, 5)
    assert len({spec.cell for spec in chosen[:4]}) == 4 and [spec.task for spec in chosen] == [0, 0, 0, 0, 1]
    assert len(spread_selection(specs, 100)) == len(specs)


def test_learned_methods_carry_their_model_in_the_spec(tmp_path):
    import hashlib

    from underground_ros.core.evaluation.runner import model_identity

    (tmp_path / "block").mkdir()
    (tmp_path / "block" / "manifest.json").write_text('{"weights": "sha256 of each file"}')
    digest = hashlib.sha256(b'{"weights": "sha256 of each file"}').hexdigest()[:16]
    models = {world: model_identity(world, tmp_path, "block") for world in ("block", "pillars")}
    assert models["pillars"] == (str(tmp_path / "block"), digest)
    assert model_identity("tunnels", tmp_path, "tunnels") == (str(tmp_path / "tunnels"), None)
    specs = plan_episodes(get_suite("small"), ["mppi", "flowmppi"], 1, RunSettings(), models)
    by_method = {spec.method: spec for spec in specs if spec.world == "pillars"}
    assert by_method["mppi"].model is None and by_method["mppi"].model_dir is None
    assert by_method["flowmppi"].model == digest and EpisodeSpec.from_dict(by_method["flowmppi"].as_dict()) == by_method["flowmppi"]


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_a_learned_episode_names_its_flow_precision_and_is_not_pooled_across_precisions(tmp_path, precision):
    """The flow's precision changes a learned flight, so it is part of a learned spec (and only of one):
    a store of float32 records resumes nothing of a bfloat16 run, and an unlearned method's specs are unchanged."""
    planned = plan_episodes(get_suite("small"), ["mppi", "flowmppi"], 1, RunSettings(flow_precision=precision))
    learned = [spec for spec in planned if spec.method == "flowmppi"]
    unlearned = [spec for spec in planned if spec.method == "mppi"]
    assert {spec.flow_precision for spec in learned} == {precision}
    assert all(spec.flow_precision is None and "flow_precision" not in spec.as_dict() for spec in unlearned)
    assert all(EpisodeSpec.from_dict(spec.as_dict()) == spec for spec in planned)
    other = "bfloat16" if precision == "float32" else "float32"
    store = ResultStore(tmp_path)
    for spec in plan_episodes(get_suite("small"), ["mppi", "flowmppi"], 1, RunSettings(flow_precision=other)):
        store.append(_record(spec))
    assert ResultStore(tmp_path).missing(planned) == learned


def test_auto_flow_precision_is_resolved_on_this_cpu(monkeypatch):
    from underground_ros.core.control import flow_mppi

    monkeypatch.setattr(flow_mppi, "has_native_bfloat16", lambda: True)
    assert RunSettings().resolved_flow_precision() == "bfloat16"
    monkeypatch.setattr(flow_mppi, "has_native_bfloat16", lambda: False)
    assert RunSettings().resolved_flow_precision() == "float32"
    assert RunSettings(flow_precision="bfloat16").resolved_flow_precision() == "bfloat16"
    with pytest.raises(InputError):
        RunSettings(flow_precision="float16")


def test_wall_time_rows_sum_each_cell_and_each_method(tmp_path):
    specs = plan_episodes(get_suite("small"), ["mppi", "al-ilqr"], 2, RunSettings())
    records = {}
    for index, spec in enumerate(specs):
        record = _record(spec)
        record["wall_s"] = float(index + 1)
        records.setdefault(spec.cell, []).append(record)
    rows = wall_time_rows(records, step_s=0.025)
    by_key = {(row["method"], row["world"]): row for row in rows}
    assert len(rows) == 4 + 2 and [row["world"] for row in rows[-2:]] == ["all", "all"]
    for cell, cell_records in records.items():
        row = by_key[cell]
        assert row["episodes"] == 2 and row["wall_s"] == pytest.approx(sum(r["wall_s"] for r in cell_records))
        assert row["sim_s"] == pytest.approx(2 * 100 * 0.025)
        assert row["real_time_factor"] == pytest.approx(row["sim_s"] / row["wall_s"], rel=1e-2)
    total = by_key[("mppi", "all")]
    assert total["episodes"] == 4
    assert total["wall_s"] == pytest.approx(by_key[("mppi", "block")]["wall_s"] + by_key[("mppi", "pillars")]["wall_s"])
    text = wall_time_markdown(rows)
    assert text.count("\n") == 2 + len(rows) and "| **MPPI** | **all** | 4 |" in text
    write_tables(_cells(), tmp_path, wall_time=rows)
    assert "### Wall time on this machine" in (tmp_path / "table.md").read_text()
    assert json.loads((tmp_path / "table.json").read_text())["wall_time"] == rows


def test_the_failures_table_splits_time_outs_and_gives_the_modes_where_two_flew():
    suites = get_suite("small")
    specs = [spec for spec in plan_episodes(suites, ["combined"], 4, RunSettings()) if spec.world == "block"]
    metrics = []
    for index, spec in enumerate(specs):
        record = _record(spec, success=index < 3)["metrics"]
        record.update(collision=False, outcome="succeeded" if index < 3 else "timed_out",
                      mode_fractions={"learned": 0.75, "safety": 0.25} if index % 2 else {"learned": 1.0})
        metrics.append(record)
    text = markdown_table(build_cells(suites, ["combined"], {("combined", "block"): metrics}, {}, resamples=50))
    # The mean of the per-flight shares (learned 0.875, safety 0.125), largest first.
    assert "| Combined | 0 | 1 | learned 88, safety 12 | — | — |  |" in text
