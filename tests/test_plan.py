"""The one planner: order from the declared dependencies, nested parameters and presets, user
inputs, keys, the declared artifacts and the publication rule."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from megovista_core.errors import InputError
from megovista_core.params import Params
from megovista_core.plan import RULE_AFTER_LAST_STAGE, RULE_QC_VERDICT, load_graph, make_plan
from megovista_core.stage import StageResult, StageSpec, UserInput, registered_stages
from tests.services.graph_for_tests import GRAPH, GRAPH_PATH


@dataclass(frozen=True, kw_only=True)
class P(Params):
    k: int = 1


def _spec(name, deps=(), **kw):
    return StageSpec(name=name, deps=tuple(deps), run=lambda *a: StageResult(), params_type=P, **kw)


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


def test_the_registry_orders_itself_by_its_dependencies_and_a_new_stage_joins() -> None:
    g = dict(registered_stages())
    assert make_plan(g).stages[0] == "ingest" and make_plan(g).stages[-1] == "qc"
    for name, spec in g.items():  # every stage after its dependencies
        order = make_plan(g).stages
        assert all(order.index(d) < order.index(name) for d in spec.deps)
    g = {"extra": _spec("extra", ["mano"]), **g}  # a plug-in stage, listed first
    order = make_plan(g).stages
    assert "extra" in order and order.index("extra") > order.index("mano")


def test_cycles_unknown_stages_and_undeclared_reads_are_refused() -> None:
    g = {"a": _spec("a", ["b"]), "b": _spec("b", ["a"])}
    with pytest.raises(InputError, match="cycle"):
        make_plan(g)
    with pytest.raises(InputError, match="unknown"):
        make_plan(GRAPH, ("nope",))
    g = {"a": _spec("a", writes=("x.csv",)), "b": _spec("b", ["a"], reads=(("a", "y.csv"),))}
    with pytest.raises(InputError, match="reads a/y.csv"):
        make_plan(g)
    with pytest.raises(TypeError, match="not one of its deps"):
        _spec("b", reads=(("a", "x.csv"),))


def test_publication_rule_follows_the_qc_stage() -> None:
    assert make_plan(GRAPH).publication_rule == RULE_QC_VERDICT
    g = {"a": _spec("a"), "b": _spec("b", ["a"])}
    assert make_plan(g).publication_rule == RULE_AFTER_LAST_STAGE
    with pytest.raises(InputError, match="qc"):  # qc registered but left out: refused unless allowed
        make_plan(GRAPH, ("motion",))
    assert make_plan(GRAPH, ("motion",), allow_ungated_publish=True).publication_rule == RULE_AFTER_LAST_STAGE


def test_nested_params_presets_and_errors_that_name_the_field() -> None:
    plan = make_plan(GRAPH)
    assert plan.params("qc", {"gates": {"min_frames": 5}}).gates.min_frames == 5
    assert plan.params("qc", {"gates": {"min_frames": 5}}).gates.max_gravity_error == 1.0  # default kept
    assert plan.params("qc", None).gates.min_frames == 2
    assert plan.params("qc", {"preset": "strict"}).gates.min_frames == 10 ** 6
    assert plan.params("qc", {"preset": "strict", "gates": {"min_frames": 7}}).gates.min_frames == 7
    with pytest.raises(InputError) as e:
        plan.params("qc", {"gates": {"min_frame": 5}})
    assert e.value.field == "qc.gates.min_frame" and "min_frames" in str(e.value)  # names the known ones
    with pytest.raises(InputError) as e:
        plan.params("qc", {"gates": {"min_frames": "five"}})
    assert e.value.field == "qc.gates.min_frames"
    with pytest.raises(InputError, match="no preset"):
        plan.params("qc", {"preset": "lax"})
    with pytest.raises(InputError, match="unknown stage"):
        plan.check_params({"nope": {}})


def test_the_real_stages_take_nested_overrides() -> None:
    plan = make_plan()
    qc = plan.params("qc", {"gates": {"frozen_speed_mm_per_frame": 0.03}})
    assert qc.gates.frozen_speed_mm_per_frame == 0.03
    with pytest.raises(InputError) as e:
        plan.params("qc", {"gates": {"frozen_speed": 0.03}})
    assert e.value.field == "qc.gates.frozen_speed"
    assert plan.params("depth", {"roi": {"focal_scales": [1.0, 2.0]}}).roi.focal_scales == (1.0, 2.0)
    for name in plan.stages:  # every stage's defaults build and survive a round trip through JSON
        p = plan.params(name)
        assert type(p).from_dict(p.to_dict()) == p


def test_keys_change_with_params_inputs_and_dependencies(tmp_path: Path) -> None:
    plan = make_plan(GRAPH)
    p = plan.params("brightness")
    base = plan.key("brightness", p, "r" * 64, {"ingest": "k1"}, {})
    assert plan.key("brightness", p, "r" * 64, {"ingest": "k1"}, {}) == base
    assert plan.key("brightness", plan.params("brightness", {"hold_s": 1.0}), "r" * 64, {"ingest": "k1"}, {}) != base
    assert plan.key("brightness", p, "r" * 64, {"ingest": "k2"}, {}) != base
    assert plan.key("brightness", p, "r" * 64, {"ingest": "k1"}, {"marks": "m" * 64}) != base
    # an input the stage does not declare does not change its key
    assert plan.key("imu", plan.params("imu"), "r" * 64, {"ingest": "k1"}, {"marks": "m" * 64}) == \
        plan.key("imu", plan.params("imu"), "r" * 64, {"ingest": "k1"}, {})
    assert set(plan.user_inputs(source="upload")) == {"marks"}


def test_user_inputs_are_checked(tmp_path: Path) -> None:
    def check(path: Path, recording: Path) -> None:
        if path.read_text() != "ok":
            raise InputError("not ok", field="x")

    u = UserInput(name="x", kind="file", source="upload", help="", check=check)
    (tmp_path / "good").write_text("ok")
    (tmp_path / "bad").write_text("no")
    u.validate(tmp_path / "good", tmp_path)
    with pytest.raises(InputError, match="not ok"):
        u.validate(tmp_path / "bad", tmp_path)
    with pytest.raises(InputError, match="not an existing file"):
        u.validate(tmp_path / "missing", tmp_path)


def test_graph_loads_from_an_import_path_and_defaults_to_the_registry() -> None:
    assert load_graph(GRAPH_PATH) == GRAPH
    assert load_graph(None) == registered_stages()
    assert "ingest" in load_graph(None)
