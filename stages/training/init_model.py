"""Whether a model file's network is the one a run trains (``train.init``, fine-tuning): its weights load into the run's
network only if every width, count and switch agrees.
"""
from __future__ import annotations

import dataclasses

from stages.model.config import NetworkConfig


def network_mismatch(stored: dict, network: NetworkConfig) -> str | None:
    """What keeps a model file's network ``stored`` (TrainConfig.network as JSON, fields at their default may be
    absent) from being ``network``: a phrase naming the first field that differs, or None if they agree."""
    fields = [f.name for f in dataclasses.fields(NetworkConfig)]
    unknown = sorted(set(stored) - set(fields))
    if unknown:
        return f"its network has fields this code does not know ({', '.join(unknown)})"
    try:
        have = NetworkConfig(**{**stored, "qstn_widths": tuple(stored.get("qstn_widths", ()))})
    except ValueError as exc:
        return f"its network is not one this code builds ({exc})"
    for name in fields:
        if getattr(have, name) != getattr(network, name):
            return (f"its network has {name} = {getattr(have, name)!r}, the run trains one with {name} = "
                    f"{getattr(network, name)!r}")
    return None
