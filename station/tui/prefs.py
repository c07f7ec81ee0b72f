"""The start dialog's remembered answers, so the next batch only needs Enter."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Prefs"]


@dataclass(frozen=True)
class Prefs:
    """The start dialog's last answers, so the next batch only needs Enter."""

    operator: str = ""
    lot: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def default_path() -> Path:
        base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        return Path(base) / "imucal-station" / "tui.json"

    @classmethod
    def load(cls, path: Path) -> Prefs:
        """A missing or broken file is no reason to refuse to start: use empty answers."""
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return cls()
        if not isinstance(data, dict):
            return cls()
        extra = {k: v for k, v in data.items() if k not in ("operator", "lot")}
        return cls(str(data.get("operator", "")), str(data.get("lot", "")), extra)

    def save(self, path: Path) -> None:
        """Atomic, so a crash mid-write leaves the previous answers."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({**self.extra, "operator": self.operator, "lot": self.lot},
                                  indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
