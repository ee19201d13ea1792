"""``qc.json`` (DESIGN 4.4, 6): ``{"verdict": "pass"|"fail", "gates": [{"name", "value",
"threshold", "passed", "detail"}], "masked": [{"hand", "first_timestamp_ns",
"last_timestamp_ns", "gate", "value", "frames"}]}``. Only ``pass`` publishes; ``masked`` lists
the hand segments held back (published with ``present = 0``, :mod:`megovista_core.qc.masking`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from megovista_core.errors import InputError
from megovista_core.qc.gates import GateResult

QC_FILE = "qc.json"
GATE_KEYS = ("name", "value", "threshold", "passed", "detail")


@dataclass
class QcReport:
    """The gates of one episode.

    Attributes:
        gates: every gate's result, in the order they ran.
        masked: the masked hand segments (``qc.json``'s ``masked`` entries).
    """

    gates: list[GateResult] = field(default_factory=list)
    masked: list[dict[str, Any]] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """``pass`` when every gate passed (and there is at least one), else ``fail``."""
        return "pass" if self.gates and all(g.passed for g in self.gates) else "fail"

    @property
    def failed(self) -> list[str]:
        """Names of the failing gates."""
        return [g.name for g in self.gates if not g.passed]

    def to_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "gates": [g.to_dict() for g in self.gates],
                "masked": list(self.masked)}

    def write(self, path: str | Path) -> Path:
        """Write ``qc.json`` (or the given file); returns its path."""
        p = Path(path)
        if p.is_dir():
            p = p / QC_FILE
        p.write_text(json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")
        return p


def write_qc_json(path: str | Path, gates: list[GateResult]) -> dict[str, Any]:
    """Write the gates as ``qc.json`` and return the written document."""
    report = QcReport(list(gates))
    report.write(path)
    return report.to_dict()


def read_qc_json(path: str | Path) -> QcReport:
    """Read a ``qc.json`` back.

    Raises:
        InputError: not the DESIGN 4.4 shape, or a verdict inconsistent with its gates.
    """
    p = Path(path)
    if p.is_dir():
        p = p / QC_FILE
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {p}: {e}", topic=str(p), rule="qc.json is JSON") from None
    if not isinstance(d, dict) or d.get("verdict") not in ("pass", "fail") or not isinstance(d.get("gates"), list):
        raise InputError("qc.json needs a verdict (pass|fail) and a list of gates", topic=str(p),
                         field="verdict", rule="DESIGN 4.4")
    gates = []
    for i, g in enumerate(d["gates"]):
        if not isinstance(g, dict) or any(k not in g for k in GATE_KEYS):
            raise InputError(f"gate {i} lacks one of {', '.join(GATE_KEYS)}", topic=str(p),
                             field=f"gates[{i}]", rule="DESIGN 4.4")
        gates.append(GateResult(g["name"], g["value"], g["threshold"], bool(g["passed"]), g["detail"]))
    masked = d.get("masked", [])
    if not isinstance(masked, list) or not all(isinstance(m, dict) for m in masked):
        raise InputError("qc.json's masked must be a list of segments", topic=str(p), field="masked",
                         rule="DESIGN 6")
    report = QcReport(gates, masked)
    if report.verdict != d["verdict"]:
        raise InputError(f"verdict {d['verdict']!r} disagrees with the gates", topic=str(p),
                         field="verdict", rule="pass iff every gate passed")
    return report
