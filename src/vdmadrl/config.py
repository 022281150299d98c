"""Frozen configuration of `vdmadrl reproduce`, with the presets smoke / quick / paper.

Defaults live in the stage dataclasses (:class:`vdmadrl.data.prepare.PrepareConfig`, ...);
a preset overrides them; command-line settings override the preset (:func:`resolve`, and
:func:`override` for nested ``--set section.field=value`` assignments). An unknown key is
an error, and the resolved config is written next to every result.
"""

from __future__ import annotations

import dataclasses
import json
import re
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from vdmadrl.data.prepare import PrepareConfig
from vdmadrl.data.preprocess import PreprocessConfig
from vdmadrl.marl.config import (
    MAX_ENSEMBLE,
    MAX_LEVELS,
    LearnerConfig,
    OfflineConfig,
    OnlineConfig,
    TrainConfig,
    within,
)
from vdmadrl.marl.registry import mixer_keys, paper_mixers
from vdmadrl.seeds import MAX_SEED
from vdmadrl.sim.registry import MODEL_NAMES
from vdmadrl.stages import EXECUTORS

__all__ = ["MAX_BATCH_CASES", "MAX_CASES", "MAX_JOBS", "PRESETS", "ReproduceConfig", "override",
           "resolve"]

MAX_CASES = 50_000
"""The most synthetic (or extra evaluation) cases per department: VitalDB holds 6,388 cases in
all; the paper's preset writes 610 and 483."""
MAX_BATCH_CASES = 4096
"""The most cases run in parallel in online training (the presets: 16)."""
MAX_JOBS = 1024
"""The most worker processes."""



@dataclass(frozen=True)
class ReproduceConfig:
    """Everything `reproduce` does.

    Attributes:
        preset: the preset's name (for the record).
        departments: which departments to run ("general", "thoracic").
        synth_cases: synthetic cases per department (ignored with a ``--source``): one
            number for every department, or a number per department
            (``{"general": 600, "thoracic": 500}``; :meth:`cases_of`).
        synth_caseend_range_s: recording-length window of the synthetic cases, ``None`` for
            VitalDB's full length mix.
        eval_cases: extra synthetic evaluation patients per department (``None``: none, the
            paper's protocol: the test split only). They are drawn from the same population
            with their own seed (``synth-eval/<department>``), prepared like the cohort and
            evaluated with the test split, in both environments; no run ever trains on them.
            Ignored with a ``--source`` (real data has no population to draw from).
        seed: the master seed; every stage derives its own from it.
        prepare: `data prepare` settings (the department is filled in per department).
        compare_models: the patient models of `sim compare` (paper Tables I/II).
        model_params: hyperparameters per model, e.g. ``{"rf": {"n_estimators": 100}}``.
        sim_model: the patient model the agents are trained in (the paper's: ``rf``).
        sim_concentrations: ``"nominal"``: the training env's CP/CE come from the pump's PK
            models on the doses and ``sim_model`` predicts the vital signs; ``"model"``:
            ``sim_model`` predicts all nine signals, the paper's form
            (:mod:`vdmadrl.sim.simulator`).
        sim_ensemble: patient models fitted for the training simulator (1, the paper: the
            model alone; M: plus M - 1 on bootstrap resamples of the training cases, for
            ``train.env.ensemble``; :mod:`vdmadrl.sim.uncertainty`).
        n_levels: action levels per drug (including 0).
        mixers, modes, seeds: the training grid (7 x 2 x seeds runs per department).
        train: the training settings of every run (mixer, mode and seed filled in).
        variants: the ablation grid (the ``robust`` preset): variant name -> ``{"set":
            [...], "modes": [...]}``, ``set`` holding :func:`override` settings of ``train``
            (``"inputs.stack=4"``) and ``modes`` the modes it applies to (default: all of
            ``modes``), and ``departments`` those it runs in (default: all). Every variant
            trains the ``mixers x modes x seeds`` grid with the same
            child seeds as the others (paired across variants) and is evaluated on the same
            patients. Empty (the default): one grid with ``train``, the paper's protocol.
        ope: also run the off-policy evaluation (FQE/WIS) of every run.
        batch_cases: cases run in parallel in online training (1 = Algorithm 1 exactly).
        stack_runs: train the seeds of each mixer x mode as one learner core, in one worker
            (:func:`vdmadrl.commands.train_runs_stacked`: the same numbers per run to float
            rounding, ~1.1-2.2x the throughput at 5 seeds, `benchmarks/train_throughput.py`;
            GRU agents and the value check included). False (the default): one worker per
            run.
        executor: ``"process"`` (a local process pool) or ``"ray"``.
        jobs: worker processes (``None``: one per core).
    """

    preset: str = "quick"
    departments: tuple[str, ...] = ("general", "thoracic")
    synth_cases: int | dict[str, int] = 60
    synth_caseend_range_s: tuple[float, float] | None = None
    eval_cases: int | None = None
    seed: int = 0
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    compare_models: tuple[str, ...] = MODEL_NAMES
    model_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    sim_model: str = "rf"
    sim_concentrations: str = "nominal"
    sim_ensemble: int = 1
    n_levels: int = 5
    mixers: tuple[str, ...] = paper_mixers()
    modes: tuple[str, ...] = ("online", "offline")
    seeds: tuple[int, ...] = (0,)
    train: TrainConfig = field(default_factory=TrainConfig)
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    ope: bool = True
    batch_cases: int = 16
    stack_runs: bool = False
    executor: str = "process"
    jobs: int | None = None

    def __post_init__(self) -> None:
        if self.eval_cases is not None and self.eval_cases < 1:
            raise ValueError(f"eval_cases must be >= 1 or None, got {self.eval_cases}")
        if self.eval_cases is not None:
            within("eval_cases", self.eval_cases, 1, MAX_CASES)
        if not isinstance(self.model_params, dict) or not all(
                isinstance(v, dict) for v in self.model_params.values()):
            raise ValueError("model_params must map a model to its hyperparameters, e.g. "
                             f"{{\"rf\": {{\"n_estimators\": 50}}}}, got {self.model_params!r}")
        if not isinstance(self.variants, dict):
            raise ValueError(f"variants must map a name to its settings, got {self.variants!r}")
        if self.sim_concentrations not in ("nominal", "model"):
            raise ValueError("sim_concentrations must be 'nominal' or 'model', "
                             f"got {self.sim_concentrations!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        from vdmadrl.data.dataset import DEPARTMENTS

        bad = sorted(set(self.departments) - set(DEPARTMENTS))
        if bad or not self.departments:
            raise ValueError(f"departments must be among {list(DEPARTMENTS)}, got "
                             f"{list(self.departments)}")
        bad = sorted(set(self.mixers) - set(mixer_keys()))
        if bad:
            raise ValueError(f"unknown mixers {bad}; known: {list(mixer_keys())}")
        bad = sorted({*self.compare_models, self.sim_model} - set(MODEL_NAMES))
        if bad:
            raise ValueError(f"unknown patient models {bad}; known: {list(MODEL_NAMES)}")
        bad = sorted(set(self.modes) - {"online", "offline"})
        if bad:
            raise ValueError(f"unknown modes {bad}; use online and/or offline")
        if isinstance(self.synth_cases, dict):
            missing = sorted(set(self.departments) - set(self.synth_cases))
            if missing:
                raise ValueError(f"synth_cases gives no count for the departments {missing}")
        counts = self.synth_cases.values() if isinstance(self.synth_cases, dict) else \
            [self.synth_cases]
        for n in counts:
            within("synth_cases", n, 1, MAX_CASES)
        for name, lo in (("n_levels", 2), ("batch_cases", 1), ("seed", 0), ("sim_ensemble", 1)):
            if getattr(self, name) < lo:
                raise ValueError(f"{name} must be >= {lo}, got {getattr(self, name)!r}")
        for name, hi in (("n_levels", MAX_LEVELS), ("batch_cases", MAX_BATCH_CASES),
                         ("seed", MAX_SEED), ("sim_ensemble", MAX_ENSEMBLE)):
            within(name, getattr(self, name), 1 if name != "seed" else 0, hi)
        if self.train.env.ensemble > self.sim_ensemble:
            raise ValueError(f"train.env.ensemble={self.train.env.ensemble} needs sim_ensemble "
                             f">= it, got {self.sim_ensemble}")
        if self.jobs is not None and self.jobs < 1:
            raise ValueError(f"jobs must be >= 1 or None, got {self.jobs!r}")
        if self.jobs is not None:
            within("jobs", self.jobs, 1, MAX_JOBS)
        if any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be replicate numbers >= 0, got {self.seeds!r}")
        for s in self.seeds:
            within("seeds", s, 0, MAX_SEED)
        self.variant_grid()  # every variant's settings must apply

    def variant_departments(self, name: str) -> tuple[str, ...]:
        """The departments variant ``name`` runs in: those of the run (``departments``) that
        the variant's own ``departments`` (default: all) name; none where they do not meet."""
        own = self.variants.get(name, {}).get("departments", self.departments)
        return tuple(d for d in self.departments if d in own)

    def variant_grid(self) -> list[tuple[str, TrainConfig, tuple[str, ...], str]]:
        """``(name, train config, modes, reference)`` of every variant; ``[("", train, modes,
        "")]`` without variants (the plain grid). ``reference`` is a d3rlpy algorithm
        (:mod:`vdmadrl.marl.reference`, offline only, one run per seed in place of the
        mixers) or ``""``."""
        if not self.variants:
            return [("", self.train, tuple(self.modes), "")]
        grid = []
        for name, spec in self.variants.items():
            if not re.fullmatch(r"[a-z0-9_]+", name):
                raise ValueError(f"variant name {name!r}: use lowercase letters, digits and _")
            if not isinstance(spec, dict) or set(spec) - {"set", "modes", "reference",
                                                          "departments"}:
                raise ValueError(f"variant {name!r}: expected {{'set': [...], 'modes': [...], "
                                 f"'reference': ALGO, 'departments': [...]}}, got {spec!r}")
            from vdmadrl.data.dataset import DEPARTMENTS

            depts = spec.get("departments", DEPARTMENTS)
            if isinstance(depts, str) or not set(depts) <= set(DEPARTMENTS) or not depts:
                raise ValueError(f"variant {name!r}: 'departments' must be a non-empty list of "
                                 f"{list(DEPARTMENTS)}, got {depts!r}")
            reference = str(spec.get("reference", ""))
            if reference and reference not in ("dqn", "double_dqn", "cql"):
                raise ValueError(f"variant {name!r}: reference must be dqn, double_dqn or cql, "
                                 f"got {reference!r}")
            sets = spec.get("set", [])
            if isinstance(sets, str) or not all(isinstance(x, str) for x in sets):
                raise ValueError(f"variant {name!r}: 'set' must be a list of PATH=VALUE strings")
            modes = tuple(m for m in spec.get("modes", self.modes) if m in self.modes)
            if reference:
                modes = tuple(m for m in modes if m == "offline")
            bad = sorted(set(spec.get("modes", ())) - {"online", "offline"})
            if bad:
                raise ValueError(f"variant {name!r}: unknown modes {bad}")
            try:
                train = override(self.train, sets)
            except ValueError as exc:
                raise ValueError(f"variant {name!r}: {exc}") from None
            grid.append((name, train, modes, reference))
        return grid

    def cases_of(self, department: str) -> int:
        """The synthetic cases of ``department``."""
        n = self.synth_cases
        return int(n[department] if isinstance(n, dict) else n)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _presets() -> dict[str, ReproduceConfig]:
    from vdmadrl.physiology.synth import PRESETS as SYNTH

    small_nets = {"epochs": 2, "hidden": 32}
    smoke_train = TrainConfig(
        learner=LearnerConfig(agent_hidden=(32, 32), target_update_interval=50),
        online=OnlineConfig(n_epochs=1, updates_per_case=2, batch_size=64, learning_starts=64),
        offline=OfflineConfig(n_updates=150, batch_size=64), checkpoint_every=10_000,
        tensorboard=False)
    quick_train = TrainConfig(
        online=OnlineConfig(n_epochs=3, updates_per_case=8),
        offline=OfflineConfig(n_updates=3000), checkpoint_every=2000, tensorboard=False)
    return {
        # small enough for CI: 12 short cases per department, tiny models, short training
        "smoke": ReproduceConfig(
            preset="smoke", synth_cases=SYNTH["smoke"].n_cases,
            synth_caseend_range_s=SYNTH["smoke"].caseend_range_s,
            prepare=PrepareConfig(preprocess=PreprocessConfig()),
            model_params={"rf": {"n_estimators": 10}, "gbr": {"n_estimators": 30},
                          "xgb": {"n_estimators": 30}, "gru": small_nets, "transformer": small_nets,
                          "gru_trans": small_nets},
            train=smoke_train),
        # make demo: 60 cases per department, VitalDB's length mix; a few minutes per run;
        # evaluated on the ~11 test cases plus 30 extra patients of the same population
        "quick": ReproduceConfig(
            preset="quick", synth_cases=SYNTH["quick"].n_cases,
            synth_caseend_range_s=SYNTH["quick"].caseend_range_s, eval_cases=30,
            model_params={"rf": {"n_estimators": 50}, "gru": {"epochs": 5},
                          "transformer": {"epochs": 5}, "gru_trans": {"epochs": 5}},
            train=quick_train),
        # the paper's scale: cohorts sized so that preprocessing keeps about the paper's 550
        # General / 459 Thoracic cases (measured at seed 0: 600 -> 542 kept, 500 -> 475), a
        # 100-tree forest, all 8 patient models (the sequence models with early stopping on
        # held-out training cases), 7 mixers x 2 modes x 5 seeds, each mixer x mode's seeds
        # trained as one stacked model, with denormals flushed to zero (1.3-1.5x on the
        # central-Q learners late in training: TrainConfig.flush_denormal)
        "paper": ReproduceConfig(
            preset="paper", synth_cases=dict(PAPER_CASES),
            synth_caseend_range_s=SYNTH["paper"].caseend_range_s, eval_cases=None,
            model_params={"rf": {"n_estimators": 100}, **{
                m: {"epochs": 10, "patience": 2} for m in ("gru", "transformer", "gru_trans")}},
            seeds=(0, 1, 2, 3, 4), stack_runs=True,
            train=TrainConfig(online=OnlineConfig(n_epochs=10), tensorboard=False,
                              flush_denormal=True)),
        # the ablation of the robust-agent options (docs/robust): the quick preset's cohorts
        # and training, 3 mixers x 2 modes x 3 seeds per variant, judged on >= 100 true
        # patients per department (the test split plus 120 extra evaluation patients)
        "robust": ReproduceConfig(
            preset="robust", synth_cases=SYNTH["quick"].n_cases,
            synth_caseend_range_s=SYNTH["quick"].caseend_range_s, eval_cases=120,
            compare_models=("rf",), model_params={"rf": {"n_estimators": 50}},
            mixers=("vdn", "qmix", "ow_qmix"), seeds=(0, 1, 2), sim_ensemble=5, ope=False,
            train=dataclasses.replace(quick_train, value_check_every=500),
            variants=ROBUST_VARIANTS),
    }


PAPER_CASES: dict[str, int] = {"general": 610, "thoracic": 483}
"""Synthetic cases per department of the ``paper`` preset: preprocessing keeps ~90 % of General
and ~95 % of Thoracic cases (600 -> 542 and 500 -> 475 at seed 0), so these give about the
paper's 550 and 459."""

_ERROR_INPUTS = '["bis_error","bis_error_integral","bis_error_slope"]'
_LONG = ["online.n_epochs=9", "offline.n_updates=9000"]  # 3x the quick budget
ROBUST_VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {},
    "inputs": {"set": [f"inputs.features={_ERROR_INPUTS}"]},
    "stack4": {"set": ["inputs.stack=4"]},
    "ensemble_mopo": {"set": ["env.ensemble=5", "env.mopo_lambda=5.0"], "modes": ["online"]},
    "ensemble_morel": {"set": ["env.ensemble=5", "env.morel_threshold=5.0",
                               "env.morel_penalty=-10.0"], "modes": ["online"]},
    "residual_noise": {"set": ["env.residual_noise=true"], "modes": ["online"]},
    "domain_rand": {"set": ["env.source=physiology"], "modes": ["online"]},
    "mixed": {"set": ["env.source=mixed"], "modes": ["online"]},
    "cql": {"set": ["learner.cql_alpha=1.0"], "modes": ["offline"]},
    "bcq": {"set": ["learner.bcq_threshold=0.3"], "modes": ["offline"]},
    # BCQ whose behaviour model sees the state alone (bcq is trapped at level 0 by one that
    # sees the previous level; docs/robust)
    "bcq_state": {"set": ["learner.bcq_threshold=0.3", "learner.bcq_last_action=false"],
                  "modes": ["offline"]},
    # ... and a permissive threshold (bcq_state still gives almost no drug: docs/robust)
    "bcq_low": {"set": ["learner.bcq_threshold=0.05"], "modes": ["offline"]},
    "bcq_state_low": {"set": ["learner.bcq_threshold=0.05", "learner.bcq_last_action=false"],
                      "modes": ["offline"]},
    "sigma10": {"set": ["env.reward_sigma=10.0"]},
    "action_penalty": {"set": ["env.action_change_penalty=0.02"]},
    "levels7": {"set": ["env.n_levels=7"]},
    "per_kg": {"set": ["env.levels_per_kg=true"]},
    "long": {"set": _LONG},
    # the value horizon at the quick budget: more target copies, or a shorter horizon
    "target20": {"set": ["learner.target_update_interval=20"]},
    "gamma95": {"set": ["learner.gamma=0.95"]},
    # a posteriori (docs/robust, first 16 variants): the two options that helped online
    "inputs_dr": {"set": [f"inputs.features={_ERROR_INPUTS}", "env.source=physiology"],
                  "modes": ["online"]},
    # a posteriori (docs/robust, 22 variants): online, the three options that helped (the
    # error inputs, domain randomization, a longer budget) with 10x the quick budget; offline,
    # the error inputs with per-kg levels (the two that did not hurt offline)
    "combo_online": {"set": [f"inputs.features={_ERROR_INPUTS}", "env.source=physiology",
                             "online.n_epochs=30"], "modes": ["online"]},
    "combo_offline": {"set": [f"inputs.features={_ERROR_INPUTS}", "env.levels_per_kg=true"],
                      "modes": ["offline"]},
    "best_online": {"set": [f"inputs.features={_ERROR_INPUTS}", "env.source=physiology",
                            "env.reward_sigma=10.0"], "modes": ["online"]},
    "best_offline": {"set": [f"inputs.features={_ERROR_INPUTS}", "learner.cql_alpha=1.0",
                             "env.reward_sigma=10.0"], "modes": ["offline"]},
    "gru": {"set": ["learner.agent=gru"]},
    "d3rlpy_cql": {"reference": "cql"},
    "d3rlpy_dqn": {"reference": "dqn"},
}
"""The ``robust`` preset's variants: the paper, each option of the robust-agent study alone,
a combination per mode, and the d3rlpy references over the joint action (``docs/options.md``,
"Options for robust agents")."""


PRESETS = ("smoke", "quick", "paper", "robust")


def resolve(preset: str, *, settings: Sequence[str] = (), **overrides: Any) -> ReproduceConfig:
    """The preset ``preset`` with ``overrides`` (top-level field names; ``None`` values are
    ignored) and then ``settings`` (``"path=value"`` strings, :func:`override`) applied.

    Raises ``ValueError`` for an unknown preset or key.
    """
    presets = _presets()
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(presets)}")
    base = presets[preset]
    names = {f.name for f in dataclasses.fields(ReproduceConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; known: {sorted(names)}")
    clean = {k: v for k, v in overrides.items() if v is not None}
    return override(dataclasses.replace(base, **clean), settings)


def override(config: Any, settings: Sequence[str]) -> Any:
    """``config`` (a frozen config dataclass) with nested assignments applied.

    Each setting is ``"path=value"``: ``path`` names a field through nested dataclasses
    (``train.learner.lr``), or a key below a dict field (``model_params.rf.n_estimators``);
    ``value`` is JSON where it parses (``1e-3``, ``[\"vdn\", \"qmix\"]``, ``null``,
    ``true``), else a plain string. Lists become tuples where the field is a tuple. Each
    dataclass on the path is rebuilt, so its own validation runs.

    >>> override(resolve("smoke"), ["train.learner.lr=0.001"]).train.learner.lr
    0.001

    Raises:
        ValueError: a malformed setting, an unknown field (the message lists the known
            ones), a value of the wrong type, or a value the dataclass rejects.
    """
    for item in settings:
        path, sep, raw = item.partition("=")
        keys = path.strip().split(".")
        if not sep or not all(keys):
            raise ValueError(f"--set {item!r}: expected PATH=VALUE, e.g. train.learner.lr=1e-3")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        config = _assign(config, keys, value, where=path)
    return config


def _assign(obj: Any, keys: list[str], value: Any, *, where: str) -> Any:
    head, rest = keys[0], keys[1:]
    if dataclasses.is_dataclass(obj):
        hints = typing.get_type_hints(type(obj))
        names = [f.name for f in dataclasses.fields(obj)]
        if head not in names:
            raise ValueError(f"--set {where}: {type(obj).__name__} has no field {head!r}; "
                             f"known: {', '.join(names)}")
        new = _assign(getattr(obj, head), rest, value, where=where) if rest else \
            _coerce(hints[head], value, where)
        try:
            return dataclasses.replace(obj, **{head: new})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"--set {where}: {exc}") from None
    if isinstance(obj, dict):
        if not rest:
            return {**obj, head: value}
        return {**obj, head: _assign(obj.get(head, {}), rest, value, where=where)}
    raise ValueError(f"--set {where}: {head!r} is below a value of type {type(obj).__name__}, "
                     "which has no fields")


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        return "a list"
    if origin is dict or tp is dict:
        return "a mapping ({...})"
    return getattr(tp, "__name__", str(tp))


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` as type ``tp`` where that is unambiguous (lists -> tuples, ints -> floats);
    a value of another type is a ValueError naming the setting and the type expected (a
    bool is not a number, a number not a mapping)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in typing.get_args(tp):
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _coerce(args[0], value, where)
        for a in args:  # the first alternative that takes the value
            try:
                return _coerce(a, value, where)
            except ValueError:
                continue
        raise ValueError(f"--set {where}: expected "
                         f"{' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if (origin is dict or tp is dict) and not isinstance(value, dict):
        raise ValueError(f"--set {where}: expected a mapping, e.g. "
                         f"{where.split('.')[-1]}={{\"key\": ...}}, got {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"--set {where}: expected a list, e.g. [1, 2], got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        return tuple(value)
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ValueError(f"--set {where}: must be one of {typing.get_args(tp)}, got {value!r}")
        return value
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if (tp in (int, float, bool, str) and not isinstance(value, tp)) or \
            (tp is int and isinstance(value, bool)):
        raise ValueError(f"--set {where}: expected {tp.__name__}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        raise ValueError(f"--set {where}: a section; set its fields ({where}.FIELD=VALUE)")
    return value
