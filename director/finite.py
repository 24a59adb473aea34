"""Which values of a batch of arrays are not finite (numpy only: env workers import this)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def nonfinite_keys(arrays: Mapping[str, np.ndarray], skip_prefix: str = "log_") -> list[str]:
    """The keys of floating-point arrays that hold a NaN or an inf (keys starting `skip_prefix` aside)."""
    bad = []
    for key, value in arrays.items():
        if key.startswith(skip_prefix):
            continue
        value = np.asarray(value)
        if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
            bad.append(key)
    return bad
