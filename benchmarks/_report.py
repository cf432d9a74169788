"""Where benchmark results go: ``reports/benchmarks/<name>.json``, printed as well."""
from __future__ import annotations

import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def write_result(name: str, result: dict) -> Path:
    """Print ``result`` as JSON and write it to reports/benchmarks/<name>.json; returns that path."""
    text = json.dumps(result, indent=1)
    print(text)
    out = REPO / "reports" / "benchmarks" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    return out
