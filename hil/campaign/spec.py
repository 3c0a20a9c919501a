"""The campaign spec: a TOML file, validated key by key, expanded into cases (docs/campaigns.md).

A campaign is a base run (experiment, configuration, controller, plant file) and what varies: grid
axes (their product) and a Monte-Carlo block (``n`` samples of each parameter from a distribution,
one master seed). Grid and Monte-Carlo combine: every grid point gets the ``n`` samples. Each case is
a plain dict (JSON-serialisable, sent to a Dask worker): its parameters by their campaign names, its
noise seed, its id.

Parameter names:

- ``plant.<key>``: a key of the plant parameter file the emulator applies: the beam-column model
  keys (``plant.k_r_e``, ``plant.Theta``, ``plant.zeta_3``, ``plant.delay_samples``, ...) and the
  ``[plant]`` table's (``plant.V_p_limit_V``, ``plant.noise_y_V``, ``plant.omega_3_scale``, ...);
- ``u_limit_V``: the controller's output limit (V at the real-time output; default the artifact's);
- ``stack_limit_V``: the stack limit as the rig sees it: ``plant.V_p_limit_V`` = v and
  ``u_limit_V`` = v / G_pa (both limits move together, as when the rig's range changes);
- ``controller``: ``"default"``, ``"quadratic"`` (the shipped artifacts) or a path (relative to the spec);
- ``mode``: ``"active"`` or ``"passive"``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from synthesis.params import ParameterError

__all__ = ["CampaignSpec", "CampaignError", "load_spec", "parse_spec", "PARAMETER_NAMES", "DISTRIBUTIONS",
           "plant_keys", "EXPERIMENTS"]

EXPERIMENTS = ("ramp", "step", "constant")
DISTRIBUTIONS = ("normal", "uniform", "lognormal", "loguniform")
#: names that are not plant keys
RUNTIME_NAMES = ("u_limit_V", "stack_limit_V", "controller", "mode")
#: largest number of cases a spec may expand to (a typo in a range should not start a million runs)
MAX_CASES = 100_000
#: the shipped artifacts by their campaign names
SHIPPED_CONTROLLERS = ("default", "quadratic")
#: longest simulated run of a case, s (every row is kept in memory until the case ends: ~75 bytes a
#: sample, 1000 s = 375 MB; the paper's ramp is 233 s at most)
MAX_DURATION_S = 1000.0


class CampaignError(ParameterError):
    """A campaign spec is malformed: the message names the key and what is accepted."""


def plant_keys() -> dict[str, dict[str, Any]]:
    """``plant.<key>`` -> {table: "model" | "plant", unit, lo, hi, lo_open, integer, doc} for every key the
    emulator applies."""
    from hil.truth import UNAPPLIED_MODEL_KEYS, PlantParams
    from synthesis.params import ModelParams

    out: dict[str, dict[str, Any]] = {}
    for cls, table in ((ModelParams, "model"), (PlantParams, "plant")):
        for f in dataclasses.fields(cls):
            if "unit" not in f.metadata or (table == "model" and f.name in UNAPPLIED_MODEL_KEYS):
                continue
            out[f"plant.{f.name}"] = {"table": table, "key": f.name, "default": f.default, **f.metadata}
    from hil.truth import DELAY_SAMPLES_RANGE

    lo, hi = DELAY_SAMPLES_RANGE  # the emulator's delay line, narrower than the design model's
    out["plant.delay_samples"] = {**out["plant.delay_samples"], "lo": lo, "hi": hi}
    return out


def _names() -> tuple[str, ...]:
    return tuple(sorted(plant_keys())) + RUNTIME_NAMES


PARAMETER_NAMES = None  # filled lazily by parameter_names() (importing the model is not free)


def parameter_names() -> tuple[str, ...]:
    """Every accepted parameter name of a grid axis or a Monte-Carlo parameter."""
    global PARAMETER_NAMES
    if PARAMETER_NAMES is None:
        PARAMETER_NAMES = _names()
    return PARAMETER_NAMES


@dataclass(frozen=True)
class Distribution:
    """One Monte-Carlo parameter: ``dist`` with its numbers; ``relative``: a factor on the base value."""

    name: str
    dist: str
    a: float  #: normal: mean; uniform/loguniform: low; lognormal: mu (of log)
    b: float  #: normal: std; uniform/loguniform: high; lognormal: sigma (of log)
    relative: bool

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.dist == "normal":
            return rng.normal(self.a, self.b, n)
        if self.dist == "uniform":
            return rng.uniform(self.a, self.b, n)
        if self.dist == "lognormal":
            return rng.lognormal(self.a, self.b, n)
        return np.exp(rng.uniform(math.log(self.a), math.log(self.b), n))  # loguniform


@dataclass
class CampaignSpec:
    """A parsed, validated campaign (see the module docstring and docs/campaigns.md)."""

    name: str
    source: Path | None
    experiment: str  #: ramp, step, constant or a CSV profile path
    mode: str
    controller: str  #: default, quadratic or a path
    plant_params: Path | None
    duration_s: float | None
    F_x_N: float | None  #: constant profile's load
    seed: int
    noise_seeds: str  #: "shared" (the plant's seed in every case) or "per_case"
    record: bool
    grid: dict[str, list[Any]] = field(default_factory=dict)
    monte_carlo_n: int = 0
    distributions: dict[str, Distribution] = field(default_factory=dict)
    description: str = ""
    raw: dict[str, Any] = field(default_factory=dict)

    # -------------------------------------------------------------------------------- expansion
    def cases(self) -> list[dict[str, Any]]:
        """Every case: ``{"id", "index", "params", "mc_factors", "seed", "base"}``, in a deterministic order.

        The id hashes what decides the case's result: the base run, the contents of the plant file, the
        CSV profile and the controller artifacts, the case's parameters and its noise seed; not its
        position. Monte-Carlo sample i draws from its own generator (master seed, i), and a per-case
        noise seed comes from (master seed, i, the grid point's values): adding a grid value or raising
        n leaves the other cases, their draws and their ids as they were.
        """
        axes = list(self.grid.items())
        points: list[dict[str, Any]] = [{}]
        for name, values in axes:
            points = [{**p, name: v} for p in points for v in values]
        mc_rows: list[dict[str, float]] = [{}]
        if self.monte_carlo_n:
            mc_rows = []
            for i in range(self.monte_carlo_n):
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, 1, i]))
                mc_rows.append({name: float(d.sample(rng, 1)[0]) for name, d in sorted(self.distributions.items())})
        base = self.base()
        inputs = self.fingerprint()
        out = []
        for pt in points:
            pt_hash = int(hashlib.sha256(json.dumps(pt, sort_keys=True).encode()).hexdigest()[:15], 16)
            for i, mc in enumerate(mc_rows):
                params: dict[str, Any] = dict(pt)
                factors: dict[str, float] = {}
                for name, v in mc.items():
                    d = self.distributions[name]
                    if d.relative:
                        factors[name] = v
                        params[name] = v * self.base_value(name, params)
                    else:
                        params[name] = v
                seed = None
                if self.noise_seeds == "per_case":
                    ss = np.random.SeedSequence([self.seed, 2, i, pt_hash])
                    seed = int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))  # 63 bits: plant.seed's range
                key = json.dumps({"base": {k: v for k, v in base.items() if k != "plant_params"}, "inputs": inputs,
                                  "params": params, "seed": seed}, sort_keys=True, default=str)
                out.append({"id": hashlib.sha256(key.encode()).hexdigest()[:12], "index": len(out), "params": params,
                            "mc_factors": factors, "seed": seed, "base": base})
        return out

    def base(self) -> dict[str, Any]:
        return {"experiment": self.experiment, "mode": self.mode, "controller": self.controller,
                "plant_params": str(self.plant_params) if self.plant_params else None,
                "duration_s": self.duration_s, "F_x_N": self.F_x_N}

    def controller_names(self) -> list[str]:
        """The controllers the cases use (shipped names or paths)."""
        return sorted({self.controller} | set(self.grid.get("controller", [])))

    def controller_bytes(self) -> dict[str, bytes]:
        """Each used controller artifact's bytes, by its campaign name."""
        from hil.campaign.case import SHIPPED, shipped_path

        return {n: (shipped_path(n) if n in SHIPPED else Path(n)).read_bytes() for n in self.controller_names()}

    def assets(self) -> dict[str, Any]:
        """What a worker needs besides the case: artifacts as bytes, the plant file and CSV profile as text."""
        return {"controllers": self.controller_bytes(),
                "plant_text": self.plant_params.read_text(encoding="utf-8") if self.plant_params else None,
                "profile_text": Path(self.experiment).read_text(encoding="utf-8")
                if self.experiment not in EXPERIMENTS else None}

    def fingerprint(self) -> dict[str, str]:
        """sha256 of the inputs given as files: plant file, CSV profile, each controller artifact."""
        a = self.assets()
        h = {f"controller:{n}": hashlib.sha256(b).hexdigest() for n, b in a["controllers"].items()}
        for k in ("plant_text", "profile_text"):
            if a[k] is not None:
                h[k] = hashlib.sha256(a[k].encode()).hexdigest()
        return h

    def base_value(self, name: str, params: dict[str, Any]) -> float:
        """The value a relative Monte-Carlo factor multiplies: the grid point's, else the base plant's."""
        if name in params and not isinstance(params[name], str):
            return float(params[name])
        if name.startswith("plant."):
            from hil.truth import load_plant_config

            cfg = load_plant_config(self.plant_params)
            meta = plant_keys()[name]
            return float(getattr(cfg.model if meta["table"] == "model" else cfg.plant, meta["key"]))
        raise CampaignError(f"monte_carlo parameter {name!r}: a relative distribution needs a numeric base value; "
                            f"give it absolute numbers (relative = false)")

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "source": str(self.source) if self.source else None, "base": self.base(),
                "seed": self.seed, "noise_seeds": self.noise_seeds, "record": self.record,
                "grid": self.grid, "monte_carlo": {"n": self.monte_carlo_n,
                                                   "parameters": {k: dataclasses.asdict(d)
                                                                  for k, d in self.distributions.items()}}}


# ------------------------------------------------------------------------------------------------ parsing

_TOP = {"campaign", "base", "grid", "monte_carlo"}
_CAMPAIGN_KEYS = {"name", "description", "seed", "noise_seeds", "record"}
_BASE_KEYS = {"experiment", "mode", "controller", "plant_params", "duration_s", "F_x_N"}
_MC_KEYS = {"n", "parameters"}
_DIST_KEYS = {"dist", "mean", "std", "low", "high", "mu", "sigma", "relative"}


def _unknown(where: str, got: set[str], accepted: set[str]) -> None:
    extra = sorted(got - accepted)
    if extra:
        raise CampaignError(f"unknown key(s) {', '.join(repr(f'{where}.{e}' if where else e) for e in extra)}; "
                            f"accepted{' in [' + where + ']' if where else ''}: {', '.join(sorted(accepted))}")


def _num(where: str, v: Any, lo: float = -math.inf, hi: float = math.inf, integer: bool = False) -> float | int:
    kind = "an integer" if integer else "a finite number"
    if math.isinf(lo) and math.isinf(hi):
        where_txt = ""
    elif math.isinf(hi):
        where_txt = f" >= {lo:g}"
    else:
        where_txt = f" in [{lo:g}, {hi:g}]"
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)) \
            or not math.isfinite(v) or not lo <= v <= hi:
        raise CampaignError(f"{where}: expected {kind}{where_txt}, got {v!r}")
    return v


def _resolve(path: str, rel_to: Path | None, where: str) -> Path:
    p = Path(path)
    if not p.is_absolute() and rel_to is not None:
        p = rel_to / p
    if not p.is_file():
        raise CampaignError(f"{where}: file {str(p)!r} does not exist")
    return p


def _check_value(name: str, v: Any, where: str, rel_to: Path | None) -> Any:
    """Validate one value of a parameter (grid entry or a drawn sample); returns it normalised."""
    if name == "controller":
        if not isinstance(v, str) or not v:
            raise CampaignError(f"{where}: expected 'default', 'quadratic' or an artifact path, got {v!r}")
        if v in SHIPPED_CONTROLLERS:
            return v
        return str(_resolve(v, rel_to, where))
    if name == "mode":
        if v not in ("active", "passive"):
            raise CampaignError(f"{where}: expected 'active' or 'passive', got {v!r}")
        return v
    if name in ("u_limit_V", "stack_limit_V"):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 < v <= 1e4:
            raise CampaignError(f"{where}: expected a finite number in (0, 10000] V, got {v!r}")
        return float(v)
    meta = plant_keys()[name]
    kind = "an integer" if meta["integer"] else "a finite number"
    lo_br = "(" if meta["lo_open"] else "["
    rng_txt = f"{kind} in {lo_br}{meta['lo']!r}, {meta['hi']!r}] {meta['unit']}".rstrip()
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and (not meta["integer"] or float(v).is_integer())
    ok = ok and math.isfinite(v) and (v > meta["lo"] if meta["lo_open"] else v >= meta["lo"]) and v <= meta["hi"]
    if not ok:
        raise CampaignError(f"{where}: parameter {name!r} expects {rng_txt}, got {v!r}")
    return int(v) if meta["integer"] else float(v)


def _axis(name: str, spec: Any, rel_to: Path | None) -> list[Any]:
    where = f'grid."{name}"'
    if name not in parameter_names():
        raise CampaignError(f"{where}: unknown parameter {name!r}; accepted: {', '.join(parameter_names())}")
    if isinstance(spec, dict):
        _unknown(f"grid.{name}", set(spec), {"start", "stop", "step", "num"})
        if "start" not in spec or "stop" not in spec or ("step" in spec) == ("num" in spec):
            raise CampaignError(f"{where}: expected a list of values or a range {{start, stop, step}} or "
                                f"{{start, stop, num}}, got {spec!r}")
        a = _num(f"{where}.start", spec["start"])
        b = _num(f"{where}.stop", spec["stop"])
        if "step" in spec:
            st = _num(f"{where}.step", spec["step"])
            if st == 0 or (b - a) / st < 0:
                raise CampaignError(f"{where}.step: expected a step that goes from start to stop, got {st!r}")
            n = int(math.floor((b - a) / st + 1e-9)) + 1
            if n > MAX_CASES:
                raise CampaignError(f"{where}: {n} values; at most {MAX_CASES}")
            values: list[Any] = [a + i * st for i in range(n)]
        else:
            n = _num(f"{where}.num", spec["num"], 1, MAX_CASES, integer=True)
            values = list(np.linspace(a, b, int(n)))
        values = [round(float(v), 12) for v in values]
    elif isinstance(spec, list):
        values = list(spec)
    else:
        values = [spec]
    if not values:
        raise CampaignError(f"{where}: expected at least one value, got an empty axis")
    out = [_check_value(name, v, f"{where}[{i}]", rel_to) for i, v in enumerate(values)]
    if len(set(map(str, out))) != len(out):
        raise CampaignError(f"{where}: expected distinct values, got {values!r}")
    return out


def _distribution(name: str, d: Any) -> Distribution:
    where = f'monte_carlo.parameters."{name}"'
    if name not in parameter_names() or name in ("controller", "mode"):
        acc = [n for n in parameter_names() if n not in ("controller", "mode")]
        raise CampaignError(f"{where}: unknown or non-numeric parameter {name!r}; accepted: {', '.join(acc)}")
    meta = plant_keys().get(name)
    if meta is not None and meta["integer"]:
        raise CampaignError(f"{where}: {name!r} is an integer parameter; draws are real numbers: give it as a "
                            f"grid axis")
    if not isinstance(d, dict):
        raise CampaignError(f"{where}: expected a table {{dist = ..., ...}}, got {d!r}")
    _unknown(where, set(d), _DIST_KEYS)
    kind = d.get("dist")
    if kind not in DISTRIBUTIONS:
        raise CampaignError(f"{where}.dist: expected one of {', '.join(DISTRIBUTIONS)}, got {kind!r}")
    rel = d.get("relative", False)
    if not isinstance(rel, bool):
        raise CampaignError(f"{where}.relative: expected true or false, got {rel!r}")
    need = {"normal": ("mean", "std"), "uniform": ("low", "high"), "lognormal": ("mu", "sigma"),
            "loguniform": ("low", "high")}[kind]
    extra = sorted(set(d) - set(need) - {"dist", "relative"})
    if extra:
        raise CampaignError(f"{where}: {kind} takes {', '.join(need)}{' (and relative)'}, got also {extra}")
    if kind == "normal" and "mean" not in d and rel:
        d = {**d, "mean": 1.0}
    missing = [k for k in need if k not in d]
    if missing:
        raise CampaignError(f"{where}: {kind} needs {', '.join(need)}; missing {', '.join(missing)}")
    a = float(_num(f"{where}.{need[0]}", d[need[0]], -1e12, 1e12))
    b = float(_num(f"{where}.{need[1]}", d[need[1]], -1e12, 1e12))
    if kind == "lognormal" and not (abs(a) <= 700 and b <= 50):
        raise CampaignError(f"{where}: expected mu in [-700, 700] and sigma <= 50 (exp overflows beyond), "
                            f"got mu = {a!r}, sigma = {b!r}")
    if kind in ("normal", "lognormal") and b <= 0:
        raise CampaignError(f"{where}.{need[1]}: expected a number > 0, got {b!r}")
    if kind in ("uniform", "loguniform") and not a < b:
        raise CampaignError(f"{where}: expected low < high, got low = {a!r}, high = {b!r}")
    if kind == "loguniform" and a <= 0:
        raise CampaignError(f"{where}.low: a log-uniform distribution needs low > 0, got {a!r}")
    return Distribution(name=name, dist=kind, a=a, b=b, relative=rel)


def parse_spec(data: dict[str, Any], source: Path | None = None) -> CampaignSpec:
    """Validate a parsed TOML mapping; raises :class:`CampaignError` naming the first bad key."""
    rel_to = source.parent if source is not None else None
    _unknown("", set(data), _TOP)
    camp = data.get("campaign", {})
    base = data.get("base", {})
    grid = data.get("grid", {})
    mc = data.get("monte_carlo", {})
    for k, v in (("campaign", camp), ("base", base), ("grid", grid), ("monte_carlo", mc)):
        if not isinstance(v, dict):
            raise CampaignError(f"[{k}]: expected a table, got {v!r}")
    _unknown("campaign", set(camp), _CAMPAIGN_KEYS)
    _unknown("base", set(base), _BASE_KEYS)
    _unknown("monte_carlo", set(mc), _MC_KEYS)
    exp = base.get("experiment")
    if exp is None:
        raise CampaignError(f"base.experiment: expected one of {', '.join(EXPERIMENTS)} or a CSV profile path, "
                            f"got nothing")
    if not isinstance(exp, str):
        raise CampaignError(f"base.experiment: expected one of {', '.join(EXPERIMENTS)} or a CSV path, got {exp!r}")
    if exp not in EXPERIMENTS:
        if not exp.lower().endswith(".csv"):
            raise CampaignError(f"base.experiment: expected one of {', '.join(EXPERIMENTS)} or a CSV profile path "
                                f"(.csv), got {exp!r}")
        exp = str(_resolve(exp, rel_to, "base.experiment"))
        from hil.profiles import ProfileError, table_profile

        try:
            table_profile(exp)  # a bad row fails here, not in every case
        except ProfileError as exc:
            raise CampaignError(f"base.experiment: {exc}") from None
    mode = _check_value("mode", base.get("mode", "active"), "base.mode", rel_to)
    controller = _check_value("controller", base.get("controller", "default"), "base.controller", rel_to)
    plant = base.get("plant_params")
    if plant is not None and (not isinstance(plant, str) or not plant):
        raise CampaignError(f"base.plant_params: expected a path to a plant parameter file (TOML), got {plant!r}")
    plant_path = _resolve(plant, rel_to, "base.plant_params") if plant is not None else None
    if plant_path is not None:
        from hil.truth import load_plant_config

        load_plant_config(plant_path)  # its own errors name its keys
    dur = base.get("duration_s")
    if dur is not None:
        dur = float(_num("base.duration_s", dur, 1e-3, MAX_DURATION_S))
    F_x = base.get("F_x_N")
    if exp == "constant":
        if dur is None:
            raise CampaignError("base.duration_s: a constant-load campaign needs a duration (s), got nothing")
        F_x = float(_num("base.F_x_N", F_x if F_x is not None else 337.0, 0.0, 1e5))
    elif F_x is not None:
        raise CampaignError(f"base.F_x_N: only a constant experiment takes a load, got {F_x!r} for {exp!r}")
    seed = int(_num("campaign.seed", camp.get("seed", 0), 0, 2**32 - 1, integer=True))
    record = camp.get("record", False)
    if not isinstance(record, bool):
        raise CampaignError(f"campaign.record: expected true (an HDF5 file per case) or false, got {record!r}")
    axes = {name: _axis(name, v, rel_to) for name, v in _flat_names(grid, "grid").items()}
    n = 0
    dists: dict[str, Distribution] = {}
    if mc:
        if "n" not in mc:
            raise CampaignError(f"monte_carlo.n: expected the number of samples, an integer in [1, {MAX_CASES}], "
                                f"got nothing")
        n = int(_num("monte_carlo.n", mc["n"], 1, MAX_CASES, integer=True))
        params = mc.get("parameters", {})
        if not isinstance(params, dict) or not params:
            raise CampaignError("monte_carlo.parameters: expected a table of parameters with distributions, "
                                "got none")
        dists = {name: _distribution(name, d) for name, d in _flat_names(params, "monte_carlo.parameters").items()}
        both = sorted(set(dists) & set(axes))
        if both:
            raise CampaignError(f"monte_carlo.parameters: {both} also a grid axis; expected each parameter in one place")
    varied = set(axes) | set(dists)
    if "stack_limit_V" in varied and varied & {"u_limit_V", "plant.V_p_limit_V"}:
        raise CampaignError(f"stack_limit_V sets u_limit_V and plant.V_p_limit_V; expected it alone, got it with "
                            f"{sorted(varied & {'u_limit_V', 'plant.V_p_limit_V'})}")
    noise_seeds = camp.get("noise_seeds", "per_case" if n else "shared")
    if noise_seeds not in ("shared", "per_case"):
        raise CampaignError(f"campaign.noise_seeds: expected 'shared' or 'per_case', got {noise_seeds!r}")
    if noise_seeds == "per_case" and "plant.seed" in varied:
        raise CampaignError("plant.seed: per-case noise seeds replace it; vary it with campaign.noise_seeds = "
                            "\"shared\"")
    name = camp.get("name", source.stem if source is not None else "campaign")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or name.startswith("."):
        raise CampaignError(f"campaign.name: expected letters, digits, '_', '-' or '.' (it names the output folder "
                            f"and the figures), got {name!r}")
    desc = camp.get("description", "")
    if not isinstance(desc, str):
        raise CampaignError(f"campaign.description: expected a string, got {desc!r}")
    spec = CampaignSpec(name=name, source=source, experiment=exp, mode=mode, controller=controller,
                        plant_params=plant_path, duration_s=dur, F_x_N=F_x, seed=seed, noise_seeds=noise_seeds,
                        record=record, grid=axes, monte_carlo_n=n, distributions=dists, description=str(desc), raw=data)
    total = int(np.prod([len(v) for v in axes.values()])) * max(n, 1)
    if total > MAX_CASES:
        raise CampaignError(f"campaign: {total} cases; at most {MAX_CASES}")
    # every drawn value within its parameter's range (a normal can leave it), and every case's plant a
    # valid one (ranges that depend on each other): refuse now, naming the case
    _check_cases(spec, rel_to)
    return spec


def _check_cases(spec: CampaignSpec, rel_to: Path | None) -> None:
    """Every case runnable as far as can be told without running it: drawn values in range (a normal can
    leave it), a valid plant (ranges that depend on each other), modes within the coupled ones, the
    controllers' sample time equal to the plant's 1/f_s. Raises naming the first case that is not."""
    from hil.campaign.case import plant_config_for
    from rt_core.artifact import ArtifactError, ControllerArtifact
    from hil.truth import coupled_modes

    plant_text = spec.plant_params.read_text(encoding="utf-8") if spec.plant_params is not None else None
    Ts: dict[str, float] = {}
    for n in spec.controller_names():
        from hil.campaign.case import SHIPPED, shipped_path

        try:
            Ts[n] = ControllerArtifact.load(shipped_path(n) if n in SHIPPED else n).Ts
        except (ArtifactError, OSError) as exc:
            raise CampaignError(f"controller {n!r}: {exc}") from None
    dofs: dict[int, int] = {}
    for case in spec.cases():
        where = f"case {case['index']} ({case['params']})"
        for pname in spec.distributions:
            _check_value(pname, case["params"][pname], f"monte_carlo.parameters.\"{pname}\" (case {case['index']}, "
                                                        f"drawn value)", rel_to)
        try:
            cfg, _ = plant_config_for(case["params"], plant_text, case["seed"])
        except ParameterError as exc:
            raise CampaignError(f"{where}: {exc}") from None
        ne = cfg.model.n_elements
        if ne not in dofs:  # the modes that couple to an input or output: a matter of the mesh's symmetry
            dofs[ne] = coupled_modes(cfg)
        if cfg.plant.n_modes > dofs[ne]:
            raise CampaignError(f"{where}: plant.n_modes = {cfg.plant.n_modes} exceeds the {dofs[ne]} modes of a plane "
                                f"that couple to the stacks, the imperfection or the gauge (n_elements = {ne}); "
                                f"0 chooses the converged basis")
        mode = case["params"].get("mode", spec.mode)
        ctrl = case["params"].get("controller", spec.controller)
        if mode == "active" and abs(Ts[ctrl] * cfg.model.f_s - 1.0) > 1e-9:
            raise CampaignError(f"{where}: controller {ctrl!r} runs at Ts = {Ts[ctrl]} s, the plant samples at "
                                f"1/f_s = {1.0 / cfg.model.f_s} s; expected the same")


def _flat_names(table: dict[str, Any], where: str) -> dict[str, Any]:
    """Accept ``plant.zeta_3 = ...`` written without quotes (TOML makes it a table ``plant``) as "plant.zeta_3"."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if k == "plant" and isinstance(v, dict):
            for kk, vv in v.items():
                out[f"plant.{kk}"] = vv
        else:
            out[k] = v
    return out


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign TOML file."""
    from synthesis.params import read_toml

    p = Path(path)
    data = read_toml(p, "campaign spec", CampaignError)
    return parse_spec(data, source=p.resolve())
