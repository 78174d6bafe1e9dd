"""``--param K=V`` parsing shared by the command-line tools."""
from __future__ import annotations

import math
from typing import Any, Iterable

from .errors import SamplerValueError, did_you_mean


def parse_value(text: str) -> Any:
    """``"1"`` -> 1, ``"0.5"`` -> 0.5, ``"true"`` / ``"yes"`` / ``"on"`` -> True (``false`` / ``no``
    / ``off`` -> False), ``"none"`` -> None, else the stripped string.  A number that is not
    finite (``nan``, ``inf``) is refused: no parameter takes one."""
    t = text.strip()
    low = t.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            v = conv(t)
        except ValueError:
            continue
        if isinstance(v, float) and not math.isfinite(v):
            raise SamplerValueError(f"parameter value {text!r} is not a finite number")
        return v
    return t


def parse_params(items: Iterable[str]) -> dict[str, Any]:
    """``["p_prime=0.5", "var=sde"]`` -> ``{"p_prime": 0.5, "var": "sde"}``."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise SamplerValueError(f"--param expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if not key:
            raise SamplerValueError(f"--param has an empty key in {item!r}")
        out[key] = parse_value(value)
    return out


def split_sampler_params(sampler_name: str, params: dict, adapter=None) -> tuple[dict, dict]:
    """Split ``params`` into sampler parameters and adapter options (``adapter.options``)."""
    from .plugins import sampler_specs

    specs = sampler_specs()
    spec = specs.get(sampler_name)
    sampler_keys = set(spec.params) if spec is not None else set()
    option_keys = set(getattr(adapter, "options", {}) or {})
    s_params, options, unknown = {}, {}, []
    for k, v in params.items():
        if k in sampler_keys:
            s_params[k] = v
        elif k in option_keys:
            options[k] = v
        else:
            unknown.append(k)
    if unknown:
        known = sorted(sampler_keys) + sorted(option_keys)
        raise SamplerValueError(f"unknown parameter(s) {', '.join(unknown)} for sampler {sampler_name!r}"
                                f"{' with adapter ' + repr(adapter.name) if adapter else ''}"
                                f"{did_you_mean(unknown, known)}; "
                                f"known: {', '.join(known)}")
    return s_params, options

