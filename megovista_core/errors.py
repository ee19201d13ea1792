"""The one error tree of the project.

``MegovistaError`` is the root. Stages raise the three kinds below; services map them to
states (``InputError`` -> failed, permanent; ``QualityError`` -> failed/qc_failed;
``TransientError`` -> retried).
"""

from __future__ import annotations


class MegovistaError(Exception):
    """Root of every error the project raises on purpose."""


class InputError(MegovistaError):
    """A bad input (upload, file, parameter): permanent, with a user-visible message.

    Args:
        message: What is wrong, for the user.
        topic: The MCAP topic, file or record concerned, if any.
        field: The field concerned, if any.
        rule: The rule that was broken, if any.
    """

    def __init__(self, message: str, *, topic: str | None = None, field: str | None = None,
                 rule: str | None = None) -> None:
        self.topic = topic
        self.field = field
        self.rule = rule
        parts = []
        if topic:
            parts.append(f"topic {topic}")
        if field:
            parts.append(f"field {field}")
        if rule:
            parts.append(f"rule: {rule}")
        where = f" [{'; '.join(parts)}]" if parts else ""
        super().__init__(f"{message}{where}")
        self.message = message


class QualityError(MegovistaError):
    """A stage ran but its output is unusable."""


class TransientError(MegovistaError):
    """Storage or network trouble; the operation may succeed when retried."""
