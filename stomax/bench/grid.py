"""The bench grid: parsing ``--samplers`` / ``--param`` / ``--steps``, expanding them into cells,
and hashing configurations.

A *cell* is one (model, sampler, sampler parameters, steps) combination: one row of the table.
Its samples come from every seed of the run.  ``--param K=V1,V2`` is a grid over the values;
several ``--param`` make a product.  A parameter applies only to the samplers that take it
(``temperature`` to all of them, ``p_prime`` only to ``interp``); ``p_prime`` and
``p_double_prime`` are the two interpolation *axes*: their values are joined, not multiplied, so
``--samplers interp --param p_prime=0,0.5,1 --param p_double_prime=0,0.5`` gives five cells.

``--spacing`` (a comma list, or ``NAME(spacing=...)`` inline) places a chain's time points:
``uniform`` (the models' own grid; a cell at uniform spacing keeps the key it had before spacings
existed), ``logsnr`` or ``karras``.  ``--nfe N[,M,...]`` replaces ``--steps``: each sampler gets
the step count that spends N network calls on one chain (:func:`cells_for_nfe`).
"""
from __future__ import annotations

import functools
import hashlib
import json
import re
from dataclasses import dataclass, field, replace
from typing import Any, Iterable, Sequence

from ..errors import SamplerValueError, did_you_mean
from ..grid import SPACINGS, resolve_spacing
from ..params import parse_value

#: groups of parameters that are alternative axes of one sampler (joined, not multiplied)
EXCLUSIVE_AXES: tuple[tuple[str, ...], ...] = (("p_prime", "p_double_prime"),)
#: parameters the bench sets itself; a user may not sweep them
RESERVED_PARAMS = ("rng", "seed")
#: the spacing of a cell that does not ask for one (the models' own grid)
DEFAULT_SPACING = "uniform"
#: ``--spacing auto`` (the default): each sampler's own (:func:`stomax.grid.resolve_spacing`)
AUTO_SPACING = "auto"


class BenchConfigError(SamplerValueError):
    """A bench argument (sampler list, parameter sweep, steps, model) is malformed."""


# --------------------------------------------------------------------------- hashing

def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON types with floats that hash the same whatever produced them."""
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if hasattr(obj, "item"):  # numpy / torch scalars
        return canonical(obj.item())
    return str(obj)


def canonical_json(obj: Any) -> str:
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def config_hash(obj: Any, n: int = 16) -> str:
    """Short sha256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:n]


# --------------------------------------------------------------------------- parsing

def split_top(text: str, sep: str = ",") -> list[str]:
    """Split on ``sep`` outside parentheses: ``"a,interp(p_prime=0.5,var=sde)"`` -> 2 parts."""
    out, depth, cur = [], 0, []
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise BenchConfigError(f"unbalanced ')' in {text!r}")
        if ch == sep and depth == 0:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    if depth:
        raise BenchConfigError(f"unbalanced '(' in {text!r}")
    out.append("".join(cur))
    return [p.strip() for p in out if p.strip()]


def parse_param(text: str) -> tuple[str, list[Any]]:
    """``"p_prime=0,0.5,1"`` -> ``("p_prime", [0, 0.5, 1])``."""
    if "=" not in text:
        raise BenchConfigError(f"--param expects KEY=V1[,V2,...], got {text!r}")
    key, _, values = text.partition("=")
    key = key.strip()
    if not key.isidentifier():
        raise BenchConfigError(f"--param {text!r}: {key!r} is not a parameter name")
    if key in RESERVED_PARAMS:
        raise BenchConfigError(f"--param {key}: the bench sets {key!r} itself "
                               "(per-molecule noise from --seeds)")
    vals = [parse_value(v) for v in values.split(",") if v.strip()]
    if not vals:
        raise BenchConfigError(f"--param {text!r} has no values")
    # keep the order the user gave, drop repeats
    seen, uniq = set(), []
    for v in vals:
        k = canonical_json(v)
        if k not in seen:
            seen.add(k)
            uniq.append(v)
    return key, uniq


def parse_sampler_item(text: str) -> tuple[str, dict[str, Any]]:
    """``"stomax"`` or ``"interp(p_prime=0.5,var=sde)"`` -> (name, fixed params)."""
    text = text.strip()
    if "(" not in text:
        return text, {}
    if not text.endswith(")"):
        raise BenchConfigError(f"sampler {text!r}: expected NAME or NAME(K=V,...)")
    name, _, inner = text[:-1].partition("(")
    params = {}
    for part in split_top(inner):
        k, vals = parse_param(part)
        if len(vals) != 1:
            raise BenchConfigError(f"sampler {text!r}: one value per inline parameter")
        params[k] = vals[0]
    return name.strip(), params


def parse_samplers(text: str | Sequence[str]) -> list[tuple[str, dict[str, Any]]]:
    items = split_top(text) if isinstance(text, str) else [t for s in text for t in split_top(s)]
    if not items:
        raise BenchConfigError("--samplers is empty")
    return [parse_sampler_item(t) for t in items]


def parse_steps(text: str | int | Sequence | None) -> list[int | None]:
    """``"50,100"`` -> [50, 100]; ``"native"`` -> [None] (the model's own grid)."""
    if text is None:
        return [None]
    if isinstance(text, int):
        return [int(text)]
    parts = split_top(text) if isinstance(text, str) else [str(t) for t in text]
    out: list[int | None] = []
    for p in parts:
        if str(p).lower() in ("native", "none", "default"):
            out.append(None)
            continue
        try:
            k = int(p)
        except ValueError:
            raise BenchConfigError(f"--steps expects integers or 'native', got {p!r}") from None
        if k < 1:
            raise BenchConfigError(f"--steps must be >= 1, got {k}")
        out.append(k)
    return list(dict.fromkeys(out))


def parse_spacings(text: str | Sequence[str] | None) -> list[str]:
    """``"uniform,logsnr"`` -> ["uniform", "logsnr"]; None -> ["auto"]."""
    if text is None:
        return [AUTO_SPACING]
    parts = split_top(text) if isinstance(text, str) else [str(t).strip() for t in text]
    bad = [p for p in parts if p.lower() not in (*SPACINGS, AUTO_SPACING)]
    if bad or not parts:
        raise BenchConfigError(f"--spacing expects {' | '.join(SPACINGS)} | {AUTO_SPACING} (or a comma list), "
                               f"got {', '.join(map(repr, bad)) or 'nothing'}")
    return list(dict.fromkeys(p.lower() for p in parts))


def parse_nfe(text: str | int | Sequence | None) -> list[int] | None:
    """``"10,20,50"`` -> [10, 20, 50] (network calls per chain); None -> None."""
    if text is None:
        return None
    parts = [text] if isinstance(text, int) else split_top(text) if isinstance(text, str) else list(text)
    out = []
    for p in parts:
        try:
            n = int(p)
        except (TypeError, ValueError):
            raise BenchConfigError(f"--nfe expects integers (network calls per chain), got {p!r}") from None
        if n < 1:
            raise BenchConfigError(f"--nfe must be >= 1, got {n}")
        out.append(n)
    if not out:
        raise BenchConfigError("--nfe is empty")
    return list(dict.fromkeys(out))


def parse_seeds(text: str | Sequence[int] | int) -> list[int]:
    """``"0,1,2"`` or ``"0-4"`` (inclusive range) -> list of ints."""
    if isinstance(text, int):
        return [text]
    if not isinstance(text, str):
        return [int(s) for s in text]
    seeds: list[int] = []
    for p in split_top(text):
        m = re.fullmatch(r"(\d+)-(\d+)", p)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise BenchConfigError(f"--seeds range {p!r} is empty")
            seeds.extend(range(lo, hi + 1))
            continue
        try:
            seeds.append(int(p))
        except ValueError:
            raise BenchConfigError(f"--seeds expects integers or ranges A-B, got {p!r}") from None
    if not seeds:
        raise BenchConfigError("--seeds is empty")
    return list(dict.fromkeys(seeds))


# --------------------------------------------------------------------------- cells

@dataclass(frozen=True)
class Cell:
    """One row of the table: a sampler with fixed parameters at one step count."""

    sampler: str
    params: dict = field(default_factory=dict, hash=False)
    steps: int | None = None
    #: the key recorded in an existing run's bench.json (reports reuse it as is)
    stored_key: str | None = field(default=None, compare=False)
    #: where the chain's time points lie (``uniform``: the model's own grid)
    spacing: str = DEFAULT_SPACING
    #: the ``--nfe`` budget this cell's step count was chosen for (not part of its identity)
    nfe_target: int | None = field(default=None, compare=False)

    def spec(self) -> dict:
        """What identifies the cell: the built sampler's own description (so ``p_prime=0`` and
        ``p_prime=0.0`` are one cell), the step count and a spacing other than uniform (so
        cells of runs from before spacings keep their keys)."""
        smp = self.build_sampler()
        if hasattr(smp, "config"):
            conf = {k: v for k, v in smp.config().items() if k not in ("seed", "rng")}
        else:  # a third-party sampler object without config()
            conf = {"name": self.sampler, "params": self.params}
        spec = {"sampler": self.sampler, "sampler_config": canonical(conf), "steps": self.steps}
        if self.spacing != DEFAULT_SPACING:
            spec["spacing"] = self.spacing
        return spec

    def key(self) -> str:
        if self.stored_key:
            return self.stored_key
        return config_hash(self.spec(), 12)

    def label(self) -> str:
        smp = self.build_sampler()
        base = smp.label() if hasattr(smp, "label") else self.sampler
        return base if self.spacing == DEFAULT_SPACING else f"{base}[{self.spacing}]"

    @functools.cached_property
    def _sampler(self):
        import stomax

        return stomax.sampler(self.sampler, **self.params)

    def build_sampler(self):
        """The cell's sampler, built once (the noise source is not the sampler's: the adapter's
        ``sample_molecules`` gets ``seed=`` and draws per-molecule noise)."""
        return self._sampler


def _axes_for(name: str, spec_params: Iterable[str] | None,
              sweeps: Sequence[tuple[str, list[Any]]]) -> list[dict]:
    """All parameter dicts of sampler ``name`` under ``sweeps``."""
    accepted = set(spec_params or ())
    mine = [(k, v) for k, v in sweeps if k in accepted]
    exclusive = [g for g in EXCLUSIVE_AXES if any(k in g for k, _ in mine)]
    plain = [(k, v) for k, v in mine if not any(k in g for g in exclusive)]
    combos: list[dict] = [{}]
    for group in exclusive:
        alts = [{k: x} for k, vals in mine if k in group for x in vals]
        combos = [{**c, **a} for c in combos for a in alts]
    for k, vals in plain:
        combos = [{**c, k: x} for c in combos for x in vals]
    return combos


def expand(samplers: Sequence[tuple[str, dict]], sweeps: Sequence[tuple[str, list[Any]]],
           steps: Sequence[int | None], spacings: Sequence[str] = (AUTO_SPACING,)) -> list[Cell]:
    """Every cell of the grid, in a stable order (samplers as given, then params, then steps,
    then spacings).  A sampler given as ``NAME(spacing=S)`` has spacing ``S`` whatever
    ``spacings`` says; ``auto`` becomes the sampler's own spacing (so a cell's key names the
    grid it samples: the family's ``uniform`` keeps the keys of runs from before spacings).

    Each sampler is built once here so a bad name or value fails before anything runs.
    """
    from ..plugins import sampler_specs

    specs = sampler_specs()
    keys = [k for k, _ in sweeps]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise BenchConfigError(f"--param {', '.join(dup)} given more than once; "
                               "give all values in one --param K=V1,V2,...")
    used: set[str] = set()
    cells: list[Cell] = []
    for name, fixed in samplers:
        fixed = dict(fixed)
        own = [fixed.pop("spacing")] if "spacing" in fixed else None
        mine = parse_spacings(own) if own is not None else list(spacings)
        if name not in specs:
            raise BenchConfigError(f"unknown sampler {name!r}; known samplers: {', '.join(sorted(specs))}")
        accepted = specs[name].params or {}
        bad = sorted(set(fixed) - set(accepted)) if accepted else []
        if bad:
            raise BenchConfigError(f"sampler {name!r} takes no parameter {', '.join(bad)}"
                                   f"{did_you_mean(bad, accepted)}; its parameters are: {', '.join(accepted)}")
        for combo in _axes_for(name, accepted, [(k, v) for k, v in sweeps if k not in fixed]):
            used.update(combo)
            params = {**fixed, **combo}
            for k in steps:
                cells.extend(Cell(name, canonical(params), k, spacing=sp) for sp in mine)
    unused = [k for k in keys if k not in used]
    if unused:
        taken = sorted({p for n, _ in samplers for p in (specs[n].params or {})})
        raise BenchConfigError(f"--param {', '.join(unused)} is taken by none of the samplers "
                               f"{', '.join(n for n, _ in samplers)}{did_you_mean(unused, taken)}; "
                               f"they take: {', '.join(taken) or 'no parameters'}")
    # validate (and de-duplicate) by building each sampler
    out, seen = [], set()
    for c in cells:
        try:
            c.build_sampler()
        except Exception as exc:  # noqa: BLE001 - re-raised with the cell named
            raise BenchConfigError(f"cell {c.sampler}{c.params or ''}: {exc}") from exc
        if c.spacing == AUTO_SPACING:
            built = c.build_sampler()
            c = replace(c, spacing=resolve_spacing(AUTO_SPACING, built))
            c.__dict__["_sampler"] = built  # the same sampler: still built once per cell
        if c.key() not in seen:
            seen.add(c.key())
            out.append(c)
    return out


def cells_for_nfe(cells: Sequence[Cell], nfes: Sequence[int], final_calls: int) -> list[Cell]:
    """Each cell at every budget of ``nfes``: the step count that spends that many network calls
    on one chain (:func:`stomax.solvers.steps_for_nfe`; ``final_calls`` = the calls a chain of the
    model makes outside its steps).  Budgets that give a sampler the same step count are one cell."""
    from ..solvers import steps_for_nfe

    out, seen = [], set()
    for c in cells:
        smp = c.build_sampler()
        for n in nfes:
            try:
                k = int(steps_for_nfe(smp, int(n), int(final_calls)))
            except (TypeError, ValueError) as exc:
                raise BenchConfigError(f"--nfe {n} for sampler {c.label()}: {exc}") from exc
            cell = replace(c, steps=k, nfe_target=int(n))
            if cell.key() not in seen:
                seen.add(cell.key())
                out.append(cell)
    return out
