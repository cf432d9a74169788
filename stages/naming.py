"""PCPNet shape names: ``<base>100k[_noise_white_<s>][_ddist_minmax[_layers]]``.

The name decides a cloud's noise level, density variant and clean twin (the name cut at ``_noise_white_``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(
    r"^(?P<base>.+?)(?:_noise_white_(?P<noise>[0-9.]+e[-+][0-9]+))?(?:_ddist_(?P<density>minmax_layers|minmax))?$"
)
_DENSITY_NAMES = {None: "uniform", "minmax": "gradient", "minmax_layers": "striped"}


@dataclass(frozen=True)
class ShapeName:
    """What a PCPNet file name says about its cloud.

    base: the name without noise or density suffixes (``armadillo100k``).
    noise: the white-noise level s as written in the name (0.01, 0.05, 0.1), 0.0 for a clean cloud.
    density: ``uniform``, ``gradient`` (``_ddist_minmax``) or ``striped`` (``_ddist_minmax_layers``).
    """

    name: str
    base: str
    noise: float
    density: str

    @property
    def clean_twin(self) -> str:
        """The noise-free cloud this one was made from: the name cut at ``_noise_white_``."""
        return self.name.split("_noise_white_")[0]


def parse_shape_name(name: str) -> ShapeName:
    """Split a PCPNet shape name into base, noise level and density variant."""
    match = _NAME.match(name)
    if match is None or not match["base"]:
        raise ValueError(f"shape name {name!r} is not of the form <base>[_noise_white_<s>][_ddist_minmax[_layers]]")
    noise = float(match["noise"]) if match["noise"] else 0.0
    return ShapeName(name=name, base=match["base"], noise=noise, density=_DENSITY_NAMES[match["density"]])


def noisy_name(base: str, noise: float) -> str:
    """The PCPNet name of ``base`` with white noise ``noise`` (``%.2e`` as the released files write it)."""
    return f"{base}_noise_white_{noise:.2e}"
