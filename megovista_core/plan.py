"""The one planner: which stages run, in what order, with which parameters, under which key.

``megovista process``, embedded serve and every fleet worker build a :class:`Plan` from the
registered graph (:func:`megovista_core.stage.registered_stages`, or a ``module:ATTR`` graph) and
ask it the same questions: the topological order (from the declared dependencies — a stage
that registers joins with no list to edit), each stage's parameters (nested overrides and
presets, validated), its user inputs and its input hash (software version, parameters, the
recording's content hash, the user inputs' content hashes and the dependencies' keys).

The publication rule lives here too: a plan with a ``qc`` stage publishes only on its
verdict; while a ``qc`` stage is registered, a plan that leaves it out is refused unless
``allow_ungated_publish`` is set.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from dataclasses import dataclass
from typing import Any, Mapping

from megovista_core import __version__
from megovista_core.errors import InputError
from megovista_core.params import Params, merge_overrides, to_plain
from megovista_core.stage import StageSpec, UserInput, registered_stages

QC_STAGE = "qc"
QC_FILE = "qc.json"  # the qc stage's verdict (DESIGN 4.4), what the publication rule reads
RULE_QC_VERDICT = "qc_verdict"
RULE_AFTER_LAST_STAGE = "after_last_stage"
PRESET_KEY = "preset"


def load_graph(graph: str | None = None) -> dict[str, StageSpec]:
    """The stage graph: the registry, or the ``{name: StageSpec}`` (or a callable returning
    one) at ``module:ATTR``."""
    if not graph:
        return registered_stages()
    module, _, attr = graph.partition(":")
    obj = getattr(importlib.import_module(module), attr or "GRAPH")
    out = dict(obj() if callable(obj) else obj)
    for name, spec in out.items():
        if spec.name != name:
            raise InputError(f"graph {graph}: key {name!r} holds stage {spec.name!r}", field="graph")
    return out


@dataclass(frozen=True)
class Plan:
    """The stages of a run, dependencies before dependants.

    Attributes:
        stages: stage names in topological order.
        specs: name -> spec, for these stages.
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
        """``qc_verdict`` when the plan has a qc stage, else ``after_last_stage``."""
        return RULE_QC_VERDICT if QC_STAGE in self.stages else RULE_AFTER_LAST_STAGE

    def user_inputs(self, source: str | None = None) -> dict[str, UserInput]:
        """The user inputs the plan's stages read (of one ``source`` if given), by name."""
        out: dict[str, UserInput] = {}
        for n in self.stages:
            for u in self.specs[n].inputs:
                if source is None or u.source == source:
                    out[u.name] = u
        return out

    def params(self, stage: str, overrides: Mapping[str, Any] | Params | None = None) -> Params:
        """The stage's parameters: defaults, then the named preset, then ``overrides`` (a
        nested mapping, or a ready instance of the stage's parameters).

        Raises:
            InputError: an unknown preset or field, a bad value (``field`` is its dotted
                path from the stage: ``qc.gates.max_scale_error``).
        """
        spec = self.specs[stage]
        if isinstance(overrides, spec.params_type):
            return overrides
        values = dict(overrides or {})
        preset = values.pop(PRESET_KEY, None)
        if preset is not None:
            if preset not in spec.presets:
                raise InputError(f"stage {stage} has no preset {preset!r}; presets: "
                                 f"{', '.join(spec.presets) or 'none'}", field=f"{stage}.{PRESET_KEY}")
            values = merge_overrides(spec.presets[preset], values)
        return spec.params_type.from_dict(values, where=stage)

    def check_params(self, params: Mapping[str, Mapping[str, Any] | Params] | None) -> dict[str, Params]:
        """Validate a whole ``{stage: {field: value}}`` mapping; the built parameters."""
        out = {}
        for stage, values in (params or {}).items():
            if stage not in self.specs:
                raise InputError(f"params for unknown stage {stage!r}; the plan has "
                                 f"{', '.join(self.stages)}", field=stage)
            if not isinstance(values, (Mapping, Params)):
                raise InputError(f"params of stage {stage} must be an object", field=stage)
            out[stage] = self.params(stage, values)
        return out

    def key(self, stage: str, params: Params, recording_sha: str, dep_keys: Mapping[str, str],
            input_hashes: Mapping[str, str]) -> str:
        """The stage run's input hash (16 hex digits): its artifact folder's name.

        Args:
            stage: the stage.
            params: its parameters.
            recording_sha: the recording's sha256.
            dep_keys: each dependency's input hash.
            input_hashes: content hashes of the user inputs given (only those this stage
                declares are used).
        """
        mine = {u: input_hashes[u] for u in self.specs[stage].input_names if u in input_hashes}
        payload = json.dumps({"stage": stage, "version": __version__, "params": to_plain(params),
                              "recording": recording_sha,
                              "deps": {d: dep_keys[d] for d in sorted(self.deps(stage))},
                              "user": dict(sorted(mine.items()))}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


def make_plan(graph: Mapping[str, StageSpec] | None = None, wanted: tuple[str, ...] | list[str] | None = None,
              *, allow_ungated_publish: bool = False) -> Plan:
    """Restrict ``graph`` (default: the registry) to ``wanted`` plus their dependencies, in
    topological order (ties in the graph's order).

    Raises:
        InputError: an unknown stage, a dependency cycle, a stage reading a file its
            dependency does not declare, or a plan without the registered qc stage (unless
            ``allow_ungated_publish``).
    """
    graph = registered_stages() if graph is None else graph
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
    for n in order:
        for dep, name in graph[n].reads:
            if name not in graph[dep].writes:
                raise InputError(f"stage {n} reads {dep}/{name}, which {dep} does not write "
                                 f"(it writes {', '.join(graph[dep].writes) or 'nothing declared'})",
                                 field="stages")
    if QC_STAGE in graph and QC_STAGE not in order and not allow_ungated_publish:
        raise InputError("the plan leaves out the registered qc stage, so labels would be "
                         "published unchecked; add qc or set allow_ungated_publish",
                         field="stages", rule="only a qc pass publishes")
    return Plan(tuple(order), {n: graph[n] for n in order})
