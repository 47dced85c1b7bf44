"""The declarative study: a YAML file crossed into trials (no Ray, no torch imported here).

A study names one env and crosses ``algo x train.eps x train.filter x seeds`` into trials; each
trial trains one policy (``sp-gym train``) and evaluates it over ``eval.eps_grid`` for every
``eval.filter`` (``sp-gym evaluate``)::

    env: sp_gym/ArmMotor-v0
    algo: ppo                                # or a list
    seeds: [0, 1, 2, 3, 4]
    train: {eps: 0.005, filter: [qp, half_sontag, none], timesteps: 400000}
    eval: {eps_grid: "0.001:0.1:12", episodes: 50, filter: [qp, none]}

Optional keys: ``train.hyperparams`` (a mapping laid over the shipped
``sp_gym/training/hyperparams/ALGO.yaml`` block of the env), ``train.hyperparams_file`` (another
yaml in that format, relative to the study file), ``train.checkpoint_freq``, ``train.eval_freq``,
``train.eval_episodes``, ``train.vec`` (``sp-gym train``'s flags of the same names;
``train.eval_freq`` defaults to the hyperparameters' ``eval_freq``, as ``sp-gym train`` does),
``eval.seed``, ``eval.which`` (``best`` or ``final``) and ``max_failures`` (retries of a trial
whose worker dies, default 2).
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sp_gym.errors import InvalidParameterError

#: Keys of each level of a study file.
TOP_KEYS = ("env", "algo", "seeds", "train", "eval", "max_failures")
TRAIN_KEYS = ("eps", "filter", "timesteps", "hyperparams", "hyperparams_file",
              "checkpoint_freq", "eval_freq", "eval_episodes", "vec")
EVAL_KEYS = ("eps_grid", "episodes", "filter", "seed", "which")
#: Defaults of the optional keys (those of ``sp-gym train`` / ``sp-gym evaluate``).
TRAIN_DEFAULTS = {"checkpoint_freq": 50_000, "eval_freq": None, "eval_episodes": 5,
                  "vec": None}
EVAL_DEFAULTS = {"seed": 10_000, "which": "best"}
MAX_FAILURES = 2


class StudyError(InvalidParameterError):
    """A study file (or study directory) that cannot be run: the message names the key and the
    fix."""


@dataclass(frozen=True)
class Trial:
    """One trial of a study: one trained policy and its evaluation.

    Attributes:
        env: the env id.
        algo: ``ppo``, ``sac`` or ``td3``.
        seed: the training seed.
        filter: the training filter (``none``: trained unfiltered).
        eps: the training ``eps``.
        timesteps: training env steps.
        hyperparams: the full hyperparameter block (shipped defaults with the study's overrides).
        checkpoint_freq, eval_freq, eval_episodes, vec: ``sp-gym train``'s flags.
        eval_grid: the evaluation ``eps`` values.
        eval_episodes_per_eps: episodes per evaluation ``eps``.
        eval_filters: filters to evaluate behind.
        eval_seed: seed of the first evaluation episode.
        eval_which: ``best`` or ``final`` model.
    """

    env: str
    algo: str
    seed: int
    filter: str
    eps: float
    timesteps: int
    hyperparams: dict[str, Any] = field(hash=False)
    checkpoint_freq: int
    eval_freq: int
    eval_episodes: int
    vec: str | None
    eval_grid: tuple[float, ...]
    eval_episodes_per_eps: int
    eval_filters: tuple[str, ...]
    eval_seed: int
    eval_which: str

    @property
    def id(self) -> str:
        """The trial's directory name, stable across runs: ``ALGO_FILTER_epsEPS_sSEED``."""
        return f"{self.algo}_{self.filter}_eps{self.eps:g}_s{self.seed}"

    def to_json(self) -> dict[str, Any]:
        """The trial as a JSON object (``trial.json``: what the trial was run with)."""
        d = asdict(self)
        d["eval_grid"] = list(self.eval_grid)
        d["eval_filters"] = list(self.eval_filters)
        return json.loads(json.dumps({"id": self.id, **d}, default=float))

    def fingerprint(self) -> str:
        """A hash of :meth:`to_json` (what makes two trials the same trial)."""
        text = json.dumps(self.to_json(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def train_argv(self, out: Path, hyperparams_file: Path) -> list[str]:
        """``sp-gym train``'s arguments for this trial (without ``--resume``/``--overwrite``)."""
        argv = ["--env", self.env, "--algo", self.algo, "--eps", repr(self.eps),
                "--filter", self.filter, "--timesteps", str(self.timesteps),
                "--seed", str(self.seed), "--out", str(out),
                "--hyperparams", str(hyperparams_file),
                "--checkpoint-freq", str(self.checkpoint_freq),
                "--eval-freq", str(self.eval_freq), "--eval-episodes", str(self.eval_episodes),
                "--threads", "1", "--no-progress-bar"]
        if self.vec is not None:
            argv += ["--vec", self.vec]
        return argv

    def eval_argv(self, run: Path) -> list[str]:
        """``sp-gym evaluate``'s arguments for this trial."""
        return ["--model", str(run), "--eps-grid", ",".join(repr(e) for e in self.eval_grid),
                "--episodes", str(self.eval_episodes_per_eps), "--seed", str(self.eval_seed),
                "--filters", ",".join(self.eval_filters), "--which", self.eval_which,
                "--no-plot"]


@dataclass(frozen=True)
class Study:
    """A parsed, validated study file.

    Attributes:
        trials: the crossed trials, in the file's order (algo, eps, filter, seed).
        max_failures: retries of a trial whose worker dies.
        source: the study file's text.
    """

    trials: tuple[Trial, ...]
    max_failures: int
    source: str


def _unknown(keys: Any, allowed: tuple[str, ...], where: str) -> None:
    for key in keys:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"allowed keys: {list(allowed)}"
            raise StudyError(f"{where}: unknown key {key!r}; {hint}")


def _as_list(value: Any, key: str) -> list[Any]:
    items = value if isinstance(value, list) else [value]
    if not items:
        raise StudyError(f"{key}: empty list; give at least one value")
    if len(set(map(str, items))) != len(items):
        raise StudyError(f"{key}: repeated values in {items}; list each value once")
    return items


def _int(value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise StudyError(f"{key}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _eps(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value) or value < 0:
        raise StudyError(f"{key}: expected a finite number >= 0, got {value!r}")
    return float(value)


def load_study(path: str | Path) -> Study:
    """Read, validate and cross a study file into its trials.

    Raises:
        StudyError: naming the key and the fix, for a missing file, bad yaml, a missing or
            unknown key, or a bad value (unknown env, algo or filter included).
    """
    file = Path(path)
    if not file.is_file():
        raise StudyError(f"study file {file}: no such file")
    text = file.read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StudyError(f"{file} is not valid yaml: {' '.join(str(exc).split())}") from None
    return parse_study(data, base=file.parent, source=text, name=str(file))


def parse_study(data: Any, base: Path = Path("."), source: str = "",
                name: str = "study") -> Study:
    """Validate a study mapping (a parsed study file) and cross it into trials; ``base`` is the
    directory ``train.hyperparams_file`` is relative to."""
    from sp_gym.evaluation import FILTERS, parse_eps_grid
    from sp_gym.registry import check_filter
    from sp_gym.training.common import ALGOS, load_hyperparams
    from sp_gym.training.train import resolve_eval_freq

    if not isinstance(data, dict):
        raise StudyError(f"{name}: expected a mapping with keys {list(TOP_KEYS[:5])}, got "
                         f"{type(data).__name__}")
    _unknown(data, TOP_KEYS, name)
    for key in ("env", "seeds", "train", "eval"):
        if key not in data:
            raise StudyError(f"{name}: missing key {key!r} (see studies/arm_filters.yaml)")
    env = data["env"]
    if not isinstance(env, str):
        raise StudyError(f"env: expected an env id such as sp_gym/ArmMotor-v0, got {env!r}")
    algos = _as_list(data.get("algo", "ppo"), "algo")
    for a in algos:
        if a not in ALGOS:
            raise StudyError(f"algo: unknown algo {a!r}; choose from {list(ALGOS)}")
    seeds = [_int(s, "seeds", 0) for s in _as_list(data["seeds"], "seeds")]
    max_failures = _int(data.get("max_failures", MAX_FAILURES), "max_failures", 0)

    train, ev = data["train"], data["eval"]
    for key, block, allowed in (("train", train, TRAIN_KEYS), ("eval", ev, EVAL_KEYS)):
        if not isinstance(block, dict):
            raise StudyError(f"{key}: expected a mapping, got {block!r}")
        _unknown(block, allowed, key)
    for key in ("eps", "filter", "timesteps"):
        if key not in train:
            raise StudyError(f"train: missing key {key!r}")
    for key in ("eps_grid", "episodes"):
        if key not in ev:
            raise StudyError(f"eval: missing key {key!r}")
    train = {**TRAIN_DEFAULTS, **train}
    ev = {**EVAL_DEFAULTS, "filter": None, **ev}
    train_eps = [_eps(e, "train.eps") for e in _as_list(train["eps"], "train.eps")]
    train_filters = _as_list(train["filter"], "train.filter")
    eval_filters = _as_list(ev["filter"], "eval.filter") if ev["filter"] is not None else None
    for key, fs in (("train.filter", train_filters), ("eval.filter", eval_filters or [])):
        for f in fs:
            if f not in FILTERS:
                raise StudyError(f"{key}: unknown filter {f!r}; choose from {list(FILTERS)}")
    timesteps = _int(train["timesteps"], "train.timesteps", 1)
    ckpt = _int(train["checkpoint_freq"], "train.checkpoint_freq", 0)
    # None: the hyperparameters' eval_freq, else sp-gym train's default (resolved per algo)
    eval_freq = (None if train["eval_freq"] is None
                 else _int(train["eval_freq"], "train.eval_freq", 0))
    eval_eps_n = _int(train["eval_episodes"], "train.eval_episodes", 1)
    if train["vec"] not in (None, "native", "dummy"):
        raise StudyError(f"train.vec: expected native or dummy, got {train['vec']!r}")
    overrides = train.get("hyperparams") or {}
    if not isinstance(overrides, dict):
        raise StudyError(f"train.hyperparams: expected a mapping of hyperparameters laid over "
                         f"the shipped defaults, got {overrides!r}")
    hp_file = train.get("hyperparams_file")
    if hp_file is not None:
        hp_file = str(base / hp_file) if not Path(hp_file).is_absolute() else str(hp_file)
    if not isinstance(ev["eps_grid"], str):
        raise StudyError(f"eval.eps_grid: expected a string 'start:stop:count' or 'a,b,c', got "
                         f"{ev['eps_grid']!r}")
    try:
        grid = tuple(parse_eps_grid(ev["eps_grid"]))
    except InvalidParameterError as exc:
        raise StudyError(f"eval.eps_grid: {exc}") from None
    episodes = _int(ev["episodes"], "eval.episodes", 1)
    eval_seed = _int(ev["seed"], "eval.seed", 0)
    if ev["which"] not in ("best", "final"):
        raise StudyError(f"eval.which: expected best or final, got {ev['which']!r}")

    trials = []
    for algo in algos:
        try:
            hp = load_hyperparams(algo, env, hp_file)
        except InvalidParameterError as exc:
            raise StudyError(f"env/algo/train.hyperparams_file: {exc}") from None
        hp = {**hp, **overrides}
        try:
            algo_eval_freq = resolve_eval_freq(eval_freq, hp)
        except InvalidParameterError as exc:
            raise StudyError(f"train.hyperparams: {exc}") from None
        for f in train_filters:
            try:
                check_filter(env, f, "train.filter")
                for g in eval_filters or ():
                    check_filter(env, g, "eval.filter")
            except InvalidParameterError as exc:
                raise StudyError(str(exc)) from None
        for eps in train_eps:
            for f in train_filters:
                for seed in seeds:
                    filters = tuple(eval_filters or dict.fromkeys([f, "none"]))
                    trials.append(Trial(
                        env=env, algo=algo, seed=seed, filter=f, eps=eps, timesteps=timesteps,
                        hyperparams=hp, checkpoint_freq=ckpt, eval_freq=algo_eval_freq,
                        eval_episodes=eval_eps_n, vec=train["vec"], eval_grid=grid,
                        eval_episodes_per_eps=episodes, eval_filters=filters,
                        eval_seed=eval_seed, eval_which=ev["which"]))
    ids = [t.id for t in trials]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:3]
        raise StudyError(f"train.eps: values too close to tell apart in trial names (e.g. "
                         f"{dup}); give eps values that differ in their first 6 significant "
                         "digits")
    return Study(trials=tuple(trials), max_failures=max_failures, source=source)
