"""What a conversion did to every tensor, and the rule that refuses silently partial loads."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


class ConversionError(ValueError):
    """A conversion that would leave tensors random or source tensors unused, without `allow_partial`."""


@dataclass
class ConversionReport:
    source: str
    source_type: str
    mapped: dict[str, str] = field(default_factory=dict)  # our name -> source name
    initialised: dict[str, str] = field(default_factory=dict)  # our name -> the rule that filled it
    ignored: dict[str, str] = field(default_factory=dict)  # source name -> why it is not needed
    missing: list[str] = field(default_factory=list)  # ours, with no source and no rule
    unexpected: list[str] = field(default_factory=list)  # source names that map nowhere
    mismatched: list[str] = field(default_factory=list)  # "ours <- source: shape vs shape"
    notes: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def problems(self) -> str:
        parts = []
        for name, items in (("missing", self.missing), ("unexpected", self.unexpected)):
            if items:
                parts.append(f"{len(items)} {name}: {', '.join(items[:8])}{' ...' if len(items) > 8 else ''}")
        if self.mismatched:
            parts.append(f"{len(self.mismatched)} shape mismatches: " + "; ".join(self.mismatched[:8]))
        return "; ".join(parts)

    def check(self, allow_partial: bool) -> None:
        if not self.complete and not allow_partial:
            raise ConversionError(
                f"{self.source} does not convert completely ({self.problems()}); pass allow_partial / "
                "--allow-partial to fill those tensors freshly and drop the unused ones"
            )

    def summary(self) -> str:
        """A short Markdown table of the counts, and the rules used."""
        rows = [
            "| tensors | count |",
            "|---|---:|",
            f"| mapped from {self.source_type} | {len(self.mapped)} |",
            f"| initialised by rule | {len(self.initialised)} |",
            f"| source tensors ignored (not needed) | {len(self.ignored)} |",
            f"| missing | {len(self.missing)} |",
            f"| unexpected | {len(self.unexpected)} |",
            f"| shape mismatches | {len(self.mismatched)} |",
        ]
        rules = sorted(set(self.initialised.values()))
        lines = [*rows, "", *(f"- initialised: {rule}" for rule in rules), *(f"- {note}" for note in self.notes)]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
