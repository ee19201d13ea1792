"""The stage plan the service runs: the core registry's graph (or another), restricted and checked.

The plan is built from :func:`megovista_core.pipeline.stages` at start-up, so a stage that lands
in the core joins the service with no code change here: it gets its queue, its task and its
place in the DAG. The **publication rule** is decided here too (:attr:`Plan.publication_rule`):

- the plan has a ``qc`` stage: labels are published only by the qc task, and only when its
  ``qc.json`` says ``"verdict": "pass"`` (or a reviewer overrides, with a reason);
- the plan has no ``qc`` stage (the core has not got one yet): labels are published after the
  last stage succeeds. This interim rule goes away when qc lands; while a ``qc`` stage is
  registered, a plan that leaves it out is refused unless ``allow_ungated_publish`` is set.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any, Mapping

from megovista_core.errors import InputError
from megovista_core.pipeline import StageSpec, stages as registered_stages

QC_STAGE = "qc"
RULE_QC_VERDICT = "qc_verdict"
RULE_AFTER_LAST_STAGE = "after_last_stage"


def load_graph(graph: str | None) -> dict[str, StageSpec]:
    """The stage graph: the core registry, or the ``{name: StageSpec}`` at ``module:ATTR``."""
    if not graph:
        return dict(registered_stages())
    module, _, attr = graph.partition(":")
    obj = getattr(importlib.import_module(module), attr or "GRAPH")
    out = dict(obj() if callable(obj) else obj)
    for name, spec in out.items():
        if spec.name != name:
            raise InputError(f"graph {graph}: key {name!r} holds stage {spec.name!r}", field="graph")
    return out


@dataclass(frozen=True)
class Plan:
    """The stages one deployment runs for every episode, in graph (topological) order.

    Attributes:
        stages: stage names, dependencies before dependants.
        specs: name -> the core's stage spec.
    """

    stages: tuple[str, ...]
    specs: Mapping[str, StageSpec]

    def deps(self, name: str) -> tuple[str, ...]:
        return tuple(d for d in self.specs[name].deps if d in self.stages)

    def successors(self, name: str) -> tuple[str, ...]:
        return tuple(n for n in self.stages if name in self.deps(n))

    def descendants(self, name: str) -> tuple[str, ...]:
        """``name`` and every stage that depends on it, directly or not, in plan order."""
        out = {name}
        for n in self.stages:
            if any(d in out for d in self.deps(n)):
                out.add(n)
        return tuple(n for n in self.stages if n in out)

    def roots(self) -> tuple[str, ...]:
        return tuple(n for n in self.stages if not self.deps(n))

    @property
    def publication_rule(self) -> str:
        """``qc_verdict`` when the plan has a qc stage, else ``after_last_stage`` (interim)."""
        return RULE_QC_VERDICT if QC_STAGE in self.stages else RULE_AFTER_LAST_STAGE

    def params(self, stage: str, overrides: Mapping[str, Any] | None) -> Any:
        """The stage's parameters: its dataclass defaults with ``overrides`` applied.

        Raises:
            InputError: an unknown field or a bad value.
        """
        spec = self.specs[stage]
        overrides = dict(overrides or {})
        known = {f.name for f in dataclasses.fields(spec.params_type)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise InputError(f"stage {stage} has no parameter {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known)) or 'none'}", field=f"params.{stage}")
        try:
            return spec.params_type(**overrides)
        except (TypeError, ValueError) as e:
            raise InputError(f"bad parameters for stage {stage}: {e}", field=f"params.{stage}") from None

    def check_params(self, params: Mapping[str, Any]) -> None:
        """Validate a whole ``{stage: {field: value}}`` mapping."""
        for stage, values in params.items():
            if stage not in self.specs:
                raise InputError(f"unknown stage {stage!r} in params; the plan has "
                                 f"{', '.join(self.stages)}", field="params")
            if not isinstance(values, Mapping):
                raise InputError(f"params.{stage} must be an object", field=f"params.{stage}")
            self.params(stage, values)


def make_plan(graph: Mapping[str, StageSpec], wanted: tuple[str, ...] | None = None,
              allow_ungated_publish: bool = False) -> Plan:
    """Restrict ``graph`` to ``wanted`` plus their dependencies, in topological order.

    Raises:
        InputError: an unknown stage, a dependency cycle, or a plan without the registered
            qc stage (unless ``allow_ungated_publish``).
    """
    names = list(wanted) if wanted else list(graph)
    want: set[str] = set()

    def add(n: str, trail: tuple[str, ...]) -> None:
        if n not in graph:
            raise InputError(f"unknown or unavailable stage {n!r}; available: {', '.join(graph)}",
                             field="stages")
        if n in trail:
            raise InputError(f"stage dependency cycle: {' -> '.join(trail + (n,))}", field="stages")
        if n in want:
            return
        for d in graph[n].deps:
            add(d, trail + (n,))
        want.add(n)

    for n in names:
        add(n, ())
    order: list[str] = []
    pending = [n for n in graph if n in want]
    while pending:  # Kahn, stable in graph order
        ready = [n for n in pending if all(d in order for d in graph[n].deps)]
        order.extend(ready)
        pending = [n for n in pending if n not in ready]
    if QC_STAGE in graph and QC_STAGE not in order and not allow_ungated_publish:
        raise InputError("the plan leaves out the registered qc stage, so labels would be "
                         "published unchecked; add qc or set allow_ungated_publish",
                         field="stages", rule="only a qc pass publishes")
    return Plan(tuple(order), {n: graph[n] for n in order})
