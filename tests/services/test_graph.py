"""The stage plan: closure, order, descendants, parameters and the publication rule."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from megovista_core.errors import InputError
from megovista_core.pipeline import StageResult, StageSpec
from services.graph import (RULE_AFTER_LAST_STAGE, RULE_QC_VERDICT, load_graph, make_plan)
from tests.services.graph_for_tests import GRAPH, GRAPH_PATH


@dataclass(frozen=True)
class P:
    k: int = 1


def _spec(name, deps=()):
    return StageSpec(name, tuple(deps), lambda *a: StageResult(), P)


def test_plan_order_closure_and_descendants() -> None:
    plan = make_plan(GRAPH, ("motion",), allow_ungated_publish=True)
    assert plan.stages == ("ingest", "imu", "motion")
    full = make_plan(GRAPH)
    assert full.stages == ("ingest", "brightness", "imu", "motion", "qc")
    assert full.descendants("imu") == ("imu", "motion", "qc")
    assert full.descendants("ingest") == full.stages
    assert full.successors("ingest") == ("brightness", "imu")
    assert full.deps("qc") == ("brightness", "motion")
    assert full.roots() == ("ingest",)


def test_topological_order_even_when_the_mapping_is_not() -> None:
    g = {"c": _spec("c", ["b"]), "a": _spec("a"), "b": _spec("b", ["a"])}
    assert make_plan(g).stages == ("a", "b", "c")


def test_cycles_and_unknown_stages_are_refused() -> None:
    g = {"a": _spec("a", ["b"]), "b": _spec("b", ["a"])}
    with pytest.raises(InputError, match="cycle"):
        make_plan(g)
    with pytest.raises(InputError, match="unknown"):
        make_plan(GRAPH, ("nope",))


def test_publication_rule_follows_the_qc_stage() -> None:
    assert make_plan(GRAPH).publication_rule == RULE_QC_VERDICT
    g = {"a": _spec("a"), "b": _spec("b", ["a"])}
    assert make_plan(g).publication_rule == RULE_AFTER_LAST_STAGE
    # qc registered but left out of the plan: refused unless explicitly allowed
    with pytest.raises(InputError, match="qc"):
        make_plan(GRAPH, ("motion",))
    assert make_plan(GRAPH, ("motion",), allow_ungated_publish=True).publication_rule == RULE_AFTER_LAST_STAGE


def test_params_are_checked_against_the_stage_dataclass() -> None:
    plan = make_plan(GRAPH)
    assert plan.params("qc", {"min_frames": 5}).min_frames == 5
    assert plan.params("qc", None).min_frames == 2
    with pytest.raises(InputError, match="no parameter"):
        plan.params("qc", {"bogus": 1})
    with pytest.raises(InputError, match="unknown stage"):
        plan.check_params({"nope": {}})


def test_graph_loads_from_an_import_path_and_defaults_to_the_registry() -> None:
    assert load_graph(GRAPH_PATH) == GRAPH
    from megovista_core.pipeline import stages

    assert load_graph(None) == stages()
    assert "ingest" in load_graph(None)
