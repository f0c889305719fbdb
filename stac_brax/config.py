"""Run configuration: one documented dataclass, the paper's presets, validation.

Defaults are the paper's Table 4; per-environment values (target entropy,
pessimism beta, dropout, training length) come from Table 5 and section 6 and
apply wherever the user left a field unset (None).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Union

from stac_brax.envs.tasks import GYM_PREFIX, TASKS, task_of

ALGORITHMS = ("stac", "sac", "droq", "tqc", "topsac", "redq")
LOOPS = ("fused", "python")


@dataclass(frozen=True)
class EnvPreset:
    """Per-task values from the paper's Table 5 and section 6, for a task of :data:`envs.tasks.TASKS`."""

    task: str  # the task's name in envs.tasks.TASKS
    target_entropy: float
    beta: float
    dropout: float
    total_steps: int
    tqc_drop: int  # TQC's quantiles dropped per critic, out of 25 (Table 5's n_drop)

    @property
    def gym_id(self) -> str:
        """The task's Gymnasium id, the name Table 5 gives."""
        return TASKS[self.task].gym_id

    @property
    def episode_length(self) -> int:
        """The task's Gymnasium time limit (1600 and 2000 steps for the BipedalWalkers)."""
        return TASKS[self.task].episode_length


# Table 5 (target entropy, beta, dropout, TQC quantile drop); 300k steps, 50k for the pendulum.
PRESETS = {preset.task: preset for preset in (
    EnvPreset("ant", -4.0, 0.5, 0.01, 300_000, 5),
    EnvPreset("halfcheetah", -3.0, 0.25, 0.0, 300_000, 0),
    EnvPreset("hopper", -1.0, 0.5, 0.005, 300_000, 5),
    EnvPreset("humanoid", -8.0, 1.0, 0.01, 300_000, 12),
    EnvPreset("inverted_double_pendulum", -1.0, 1.0, 0.01, 50_000, 3),
    EnvPreset("walker2d", -3.0, 0.5, 0.0, 300_000, 5),
    EnvPreset("BipedalWalker-v3", -2.0, 0.5, 0.005, 300_000, 3),
    EnvPreset("BipedalWalkerHardcore-v3", -2.0, 0.0, 0.0, 300_000, 1),
)}
DEFAULT_EPISODE_LENGTH = 1000
# Baselines' dropout when --dropout is not given: DroQ's 0.01 (Table 4), none for the others.
BASELINE_DROPOUT = {"sac": 0.0, "droq": 0.01, "tqc": 0.0, "topsac": 0.0, "redq": 0.0}
# TQC's quantiles dropped per critic on envs without a preset (TQC paper's default).
DEFAULT_TQC_DROP = 2
NUM_QUANTILES = 25  # per critic, TQC and TOP-SAC (Table 4)
# Envs the paper did not run: SAC's usual -|A| entropy, mid-range beta and dropout.
DEFAULT_BETA = 0.5
DEFAULT_DROPOUT = 0.01
DEFAULT_TOTAL_STEPS = 300_000
# --beta bandit's arms: every beta Table 5 tunes a task to.
BANDIT_ARMS = (0.0, 0.25, 0.5, 1.0)
BETA_RULES = ("auto", "bandit")


class ConfigError(ValueError):
    """A bad setting; its message is one line naming the field and accepted values."""


# What kind of setting a Config field is, which decides who may change it where:
#   program  shapes the compiled programs (the default): a new value needs a new compile;
#   traced   a hyperparameter traced into the programs: a new value reuses them (the compile-cache
#            key ignores it);
#   host     read by the host driver only (seeding, schedule of evaluations and checkpoints,
#            output): a reused Setup and its programs take the caller's value.
FIELD_KINDS = ("program", "traced", "host")


def option(default, help: str, kind: str = "program", sweep: tuple = (), setting: bool = True,
           rule: Optional[str] = None):
    """A Config field: its default, its --help text (the CLI makes one flag of each field), and
    what it is: its ``kind`` (FIELD_KINDS), the algorithms whose --sweep may vary it
    (``sweep``), whether two runs that differ in it are different settings in a report
    (``setting``: False for how a run was run, e.g. its seed or output), and the --beta rule
    it belongs to (``rule``)."""
    assert kind in FIELD_KINDS, kind
    return dataclasses.field(default=default, metadata={"help": help, "kind": kind, "sweep": tuple(sweep),
                                                        "setting": setting, "rule": rule})


@dataclass(frozen=True)
class Config:
    """Every setting of a run. ``None`` means: take the env's paper preset."""

    env: str = option("halfcheetah",
        "Env name: the paper's MJX tasks ant, halfcheetah, hopper, humanoid, inverted_double_pendulum, "
        "walker2d (or their Gymnasium ids, Hopper-v4...); its Box2D tasks BipedalWalker-v3 and "
        "BipedalWalkerHardcore-v3; gym:<id> for any Gymnasium env (stepped on the host); brax:<name> for "
        "Brax's envs (plain name where it does not collide: inverted_pendulum).")
    algo: str = option("stac", "Algorithm: stac, or a paper baseline: sac, droq, tqc, topsac, redq.")
    num_envs: int = option(16, "Envs stepped as one batch; one vector step adds num_envs transitions.")
    utd: float = option(1,
        "Gradient updates per transition (UTD ratio G); a vector step runs num_envs*utd updates, which must "
        "be a whole number (e.g. --num_envs 128 --utd 0.0625: 8 updates per vector step).")
    total_steps: Optional[int] = option(None,
        "Transitions to collect (preset: 300k, 50k for inverted_double_pendulum).")
    start_steps: int = option(10_000, "Transitions collected with uniformly random actions before any update.")
    buffer_size: int = option(1_000_000,
        "Replay capacity in transitions (allocated: min(buffer_size, total_steps + num_envs)).")
    batch_size: int = option(256, "Minibatch size of each gradient update.")
    eval_every: int = option(5_000, "Evaluate after every this many transitions (paper protocol: 1000).",
                             kind="host")
    eval_episodes: int = option(5, "Evaluation episodes, run as one batch of separate envs (paper protocol: 1).")
    seed: int = option(0, "Seed of everything: network init, envs, dropout, sampling.", kind="host", setting=False)
    seeds: int = option(1, "Independent runs with seeds seed..seed+seeds-1, trained together as one vmapped program.",
                        setting=False)
    workers: str = option("1",
        "Worker processes for a batch of runs (--seeds/--sweep): a number, or auto (one per CPU core this "
        "process may use); each is pinned to its own cores and trains its share of the runs as one compiled "
        "program, into the same run directory.", kind="host", setting=False)
    sweep: tuple = option((),
        "Hyperparameter grid, NAME=V1,V2,... per flag, repeatable (e.g. --sweep beta=0,0.5 --sweep "
        "dropout=0,0.01); the values are traced, so the whole grid (times --seeds) is one compiled program.",
        setting=False)
    loop: str = option("fused",
        "fused: act, env step, insert and updates compiled into one scan; python: one jitted call each per "
        "vector step (a per-step Python-loop reference for wall-clock comparisons).")
    shard_envs: bool = option(False,
        "One run only: split its env batch (num_envs) over the devices (e.g. 2 CPU host devices with "
        "XLA_FLAGS=--xla_force_host_platform_device_count=2, or GPUs); replay buffer and networks stay whole "
        "on every device, which all run the same updates. (docs/distributed.md).")
    beta: Union[float, str, None] = option(None,
        "STAC only: pessimism on the critic's sigma in TD target and policy loss (preset: Table 5); 'auto' "
        "learns it online from the critic's measured bias on recent finished episodes; 'bandit' picks it "
        "among --beta_bandit_arms after every training episode, TOP's bandit (docs/algorithm.md).",
        kind="traced", sweep=("stac",))
    beta_auto_start: float = option(0.5, "--beta auto: beta before the first adjustment.", kind="traced",
                                    rule="auto")
    beta_auto_rate: float = option(0.01,
        "--beta auto: step per adjustment (one per 1000 transitions), times the measured bias over its "
        "moving average.", rule="auto")
    beta_auto_down: float = option(1.0,
        "--beta auto: the fraction of --beta_auto_rate taken by a step that lowers beta, in (0, 1]; below 1, "
        "beta falls more slowly than it rises (1: the symmetric rule).", rule="auto")
    beta_auto_max: float = option(2.0, "--beta auto: beta stays in [0, this].", rule="auto")
    beta_auto_window: Optional[int] = option(None,
        "--beta auto: recent transitions read back to measure the bias (default: 2 * episode_length * "
        "num_envs, at least one whole episode per env).", rule="auto")
    beta_bandit_arms: tuple = option(BANDIT_ARMS,
        "--beta bandit: the betas it chooses among (default: the values Table 5 tunes beta to).", rule="bandit")
    dropout: Optional[float] = option(None,
        "Dropout rate in [0, 1) of critic and policy for stac (preset: Table 5); of the critics only for the "
        "baselines (default: droq 0.01, others 0).", sweep=("stac",))
    quantile_drop: Optional[int] = option(None,
        "TQC only: top quantiles dropped per critic from the pooled target, out of 25 (preset: Table 5, else "
        "2).")
    target_entropy: Optional[float] = option(None,
        "Target policy entropy for the temperature (preset: Table 5, else -action_size).", kind="traced",
        sweep=ALGORITHMS)
    target_dropout: bool = option(True, "Keep dropout on in the target critic; off is the paper's 'ntd' ablation.")
    gamma: float = option(0.99, "Discount factor.", kind="traced", sweep=ALGORITHMS)
    critic_lr: float = option(1e-3, "Adam learning rate of the critic.", kind="traced", sweep=ALGORITHMS)
    actor_lr: float = option(3e-4, "Adam learning rate of the policy.", kind="traced", sweep=ALGORITHMS)
    alpha_lr: float = option(3e-4, "Adam learning rate of log alpha.", kind="traced", sweep=ALGORITHMS)
    init_alpha: float = option(1.0, "Initial temperature alpha.")
    polyak: float = option(0.995, "Target-critic smoothing rho: theta_bar <- rho*theta_bar + (1-rho)*theta.",
                           kind="traced", sweep=ALGORITHMS)
    hidden: tuple = option((256, 256), "Hidden layer widths of critic and policy.")
    episode_length: Optional[int] = option(None,
        "Time limit in env steps; reaching it is truncation, which still bootstraps (preset: the task's "
        "Gymnasium limit, 1000 for the MuJoCo tasks, 1600 BipedalWalker, 2000 BipedalWalkerHardcore; gym:<id>"
        " envs their registered limit; else 1000).")
    eval_deterministic: bool = option(True,
        "Evaluate with the policy's mean action and dropout off (else sample, dropout on).")
    checkpoint_every: Optional[int] = option(None,
        "Transitions between resume checkpoints (default: every eval, less often for states over 256 MiB).",
        kind="host", setting=False)
    chunk_steps: int = option(1_000,
        "Transitions per compiled chunk between progress-bar updates (rounded up to num_envs).", setting=False)
    tensorboard: bool = option(False,
        "Also write TensorBoard event files into each run directory (extra: pip install -e '.[tensorboard]').",
        kind="host", setting=False)
    wandb_project: Optional[str] = option(None,
        "Also log each run to this Weights & Biases project; WANDB_MODE=offline/disabled respected (extra: "
        "'.[wandb]').", kind="host", setting=False)
    out: Optional[str] = option(None, "Run directory (default runs/<env>-<algo>-seed<k>-<time>).", kind="host",
                                setting=False)

    # -- derived values -------------------------------------------------------
    @property
    def preset(self) -> Optional[EnvPreset]:
        """Table 5's values for the env's task; faster variants (``hopper_fast``),
        Brax's versions (``brax:hopper``) and the Gymnasium originals through the
        bridge (``gym:Hopper-v4``) of a paper task take that task's."""
        task = task_of(self.env)
        return PRESETS[task.name] if task is not None else None

    @property
    def beta_is_auto(self) -> bool:
        """Whether beta is learned online from the critic's bias (``--beta auto``, stac_brax.adaptive_beta)."""
        return self.beta == "auto"

    @property
    def beta_is_bandit(self) -> bool:
        """Whether a bandit picks beta among ``beta_bandit_arms`` (``--beta bandit``, stac_brax.bandit)."""
        return self.beta == "bandit"

    @property
    def initial_beta(self) -> float:
        """The agent's beta before a rule moves it: the number given, --beta auto's start value, or
        --beta bandit's first arm (the loop replaces that with the bandit's first draw)."""
        if self.beta_is_auto:
            return self.beta_auto_start
        return self.beta_bandit_arms[0] if self.beta_is_bandit else self.beta

    def with_fixed_beta(self) -> "Config":
        """This config with beta fixed at :attr:`initial_beta` and the rules' own settings at their
        defaults: for what reads no learned beta (evaluation), which a rule's state would not fit."""
        return dataclasses.replace(self, beta=self.initial_beta, **_beta_rule_defaults())

    @property
    def steps_per_chunk(self) -> int:
        """Vector steps in one compiled chunk."""
        return max(1, math.ceil(self.chunk_steps / self.num_envs))

    @property
    def updates_per_vector_step(self) -> int:
        """Gradient updates after each vector step of num_envs transitions: num_envs * utd."""
        return int(round(self.num_envs * self.utd))

    @property
    def buffer_capacity(self) -> int:
        return min(self.buffer_size, self.total_steps + self.num_envs)

    def resolved(self, action_size: Optional[int] = None) -> "Config":
        """Fills every None field from the env's preset (target entropy needs action_size)."""
        preset = self.preset
        updates = {}
        if self.total_steps is None:
            updates["total_steps"] = preset.total_steps if preset else DEFAULT_TOTAL_STEPS
        if self.beta is None:
            updates["beta"] = preset.beta if preset else DEFAULT_BETA
        if self.dropout is None:
            if self.algo in BASELINE_DROPOUT:
                updates["dropout"] = BASELINE_DROPOUT[self.algo]
            else:
                updates["dropout"] = preset.dropout if preset else DEFAULT_DROPOUT
        if self.quantile_drop is None:
            updates["quantile_drop"] = preset.tqc_drop if preset else DEFAULT_TQC_DROP
        if self.episode_length is None:
            updates["episode_length"] = preset.episode_length if preset else _registered_time_limit(self.env)
        if self.target_entropy is None:
            if preset is not None:
                updates["target_entropy"] = preset.target_entropy
            elif action_size is not None:
                updates["target_entropy"] = -float(action_size)
        return dataclasses.replace(self, **updates)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["sweep"] = list(self.sweep)
        d["beta_bandit_arms"] = list(self.beta_bandit_arms)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config fields: {', '.join(unknown)}")
        d = dict(d)
        for name in ("hidden", "sweep", "beta_bandit_arms"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)


def _registered_time_limit(env: str) -> int:
    """A ``gym:<id>`` env's registered max_episode_steps; 1000 for every other env."""
    if env.startswith(GYM_PREFIX):
        import gymnasium

        try:
            limit = gymnasium.spec(env.removeprefix(GYM_PREFIX)).max_episode_steps
        except gymnasium.error.Error:  # an unknown id: refused later, by name, when the env is built
            limit = None
        if limit:
            return int(limit)
    return DEFAULT_EPISODE_LENGTH


def field_help() -> dict:
    """Field name -> its --help text."""
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(Config)}


def _check_utd(cfg: Config) -> None:
    """--utd: a positive number with num_envs * utd a whole number of updates per vector step."""
    if not isinstance(cfg.num_envs, int) or isinstance(cfg.num_envs, bool) or cfg.num_envs <= 0:
        raise ConfigError(f"--num_envs must be a positive integer, got {cfg.num_envs!r}")
    if isinstance(cfg.utd, bool) or not isinstance(cfg.utd, (int, float)) or not (cfg.utd > 0 and math.isfinite(cfg.utd)):
        raise ConfigError(f"--utd must be a positive number, got {cfg.utd!r}")
    updates = cfg.num_envs * cfg.utd
    if abs(updates - round(updates)) > 1e-9 * max(1.0, updates) or round(updates) < 1:
        low, high = max(1, math.floor(updates)), max(1, math.ceil(updates))
        options = sorted({low, high})
        valid = " or ".join(f"{k / cfg.num_envs:.12g} ({k} per vector step)" for k in options)
        raise ConfigError(f"--utd {cfg.utd:g} with --num_envs {cfg.num_envs} gives {updates:g} updates per vector "
                          f"step, which must be a whole number >= 1; nearest: --utd {valid}")


def _is_beta(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float)) and x >= 0 and math.isfinite(x)


def fields_of_kind(*kinds: str) -> tuple:
    """The Config fields of these FIELD_KINDS, in field order."""
    return tuple(f.name for f in dataclasses.fields(Config) if f.metadata["kind"] in kinds)


def sweepable_fields() -> dict:
    """{field: the algorithms whose --sweep may vary it}: the traced hyperparameters of their agents
    (STAC traces its dropout rate and beta; the baselines build dropout into their critics)."""
    return {f.name: f.metadata["sweep"] for f in dataclasses.fields(Config) if f.metadata["sweep"]}


def not_settings() -> frozenset:
    """Fields that say how a run was run (seed, output, batching, checkpoints), never what it trained:
    two runs that differ only in them are seeds of one setting in a report."""
    return frozenset(f.name for f in dataclasses.fields(Config) if not f.metadata["setting"])


# Each adaptive-beta rule's own flags; set away from their defaults under another --beta they would do nothing.
BETA_RULE_OPTIONS = {rule: tuple(f.name for f in dataclasses.fields(Config) if f.metadata["rule"] == rule)
                     for rule in BETA_RULES}


def program_fields(cfg: Config) -> dict:
    """The config as the compiled programs see it, for the compile-time record's key
    (:mod:`stac_brax.compile_cache`): STAC's nonzero dropout rate and numeric beta are traced
    (only dropout's being on and a beta rule's name shape the program; the baselines' rate is
    built into their critics), and a beta rule's settings count only where that rule runs."""
    fields = cfg.to_dict()
    if cfg.algo == "stac":
        fields["dropout"] = cfg.dropout > 0
        fields["beta_auto"] = cfg.beta_is_auto
        if cfg.beta_is_bandit:
            fields["beta_bandit"] = True
    for rule, names in BETA_RULE_OPTIONS.items():
        if cfg.beta != rule:
            for name in names:
                fields.pop(name)
    return fields


def _beta_rule_defaults() -> dict:
    """{flag name: default} of every adaptive-beta rule's own flags."""
    names = sum(BETA_RULE_OPTIONS.values(), ())
    return {f.name: f.default for f in dataclasses.fields(Config) if f.name in names}


def _check_beta(cfg: Config) -> None:
    """--beta: a finite number >= 0, or 'auto' / 'bandit' for STAC with its rule's settings in range."""
    if not (cfg.beta in BETA_RULES if isinstance(cfg.beta, str) else _is_beta(cfg.beta)):
        raise ConfigError(f"--beta must be a finite number >= 0, auto or bandit, got {cfg.beta!r}")
    defaults = _beta_rule_defaults()
    for rule, names in BETA_RULE_OPTIONS.items():
        unused = [name for name in names if cfg.beta != rule and getattr(cfg, name) != defaults[name]]
        if unused:
            raise ConfigError(f"--{unused[0]} is a setting of --beta {rule}, but --beta is {cfg.beta}; "
                              f"add --beta {rule} or drop --{unused[0]}")
    if not isinstance(cfg.beta, str):
        return
    if cfg.algo != "stac":
        raise ConfigError(f"--beta {cfg.beta} is STAC's adaptive pessimism; --algo {cfg.algo} has no beta")
    if cfg.loop != "fused":
        raise ConfigError(f"--beta {cfg.beta} needs --loop fused")
    if cfg.shard_envs:
        raise ConfigError(f"--beta {cfg.beta} learns one beta from all the run's envs: drop --shard_envs")
    if any(str(spec).partition("=")[0].strip() == "beta" for spec in cfg.sweep):  # "NAME=V1,V2,..."
        raise ConfigError(f"--beta {cfg.beta} learns beta: drop beta from --sweep")
    if cfg.beta_is_bandit:
        arms = cfg.beta_bandit_arms
        if not (isinstance(arms, tuple) and len(arms) >= 2 and all(_is_beta(a) for a in arms)):
            raise ConfigError(f"--beta_bandit_arms must be two or more finite numbers >= 0, got {arms!r}")
        return
    if not (cfg.beta_auto_max > 0 and math.isfinite(cfg.beta_auto_max)):
        raise ConfigError(f"--beta_auto_max must be a finite number > 0, got {cfg.beta_auto_max}")
    if not 0 <= cfg.beta_auto_start <= cfg.beta_auto_max:
        raise ConfigError(f"--beta_auto_start must lie in [0, --beta_auto_max = {cfg.beta_auto_max:g}], "
                          f"got {cfg.beta_auto_start}")
    if not (cfg.beta_auto_rate >= 0 and math.isfinite(cfg.beta_auto_rate)):
        raise ConfigError(f"--beta_auto_rate must be a finite number >= 0, got {cfg.beta_auto_rate}")
    if not 0 < cfg.beta_auto_down <= 1:
        raise ConfigError(f"--beta_auto_down must lie in (0, 1], got {cfg.beta_auto_down}")
    window = cfg.beta_auto_window
    if window is not None and (not isinstance(window, int) or window <= 0 or window % cfg.num_envs):
        raise ConfigError(f"--beta_auto_window must be a positive multiple of --num_envs ({cfg.num_envs}), "
                          f"got {window!r}")
    window = window or 2 * cfg.episode_length * cfg.num_envs
    if cfg.total_steps < cfg.start_steps + window:
        raise ConfigError(f"--beta auto adjusts beta once --start_steps + the window ({cfg.start_steps} + {window}) "
                          f"transitions were collected, beyond --total_steps {cfg.total_steps}; raise --total_steps "
                          "or lower --beta_auto_window")
    if window > cfg.buffer_capacity:
        raise ConfigError(f"--beta auto reads back {window} transitions but the replay buffer holds "
                          f"{cfg.buffer_capacity}; raise --buffer_size or lower --beta_auto_window")


def requested_workers(cfg: Config) -> Optional[int]:
    """``--workers`` parsed: a positive number, or None for auto (one per usable core, decided
    where the cores are known: stac_brax.workers.count). Raises ConfigError for anything else."""
    value = str(cfg.workers).strip().lower()
    if value == "auto":
        return None
    if not (value.isdigit() and int(value) > 0):
        raise ConfigError(f"--workers must be a positive integer or auto, got {cfg.workers!r}")
    return int(value)


def validate(cfg: Config) -> None:
    """Raises ConfigError (one line) on the first bad setting of a resolved config."""
    if cfg.algo not in ALGORITHMS:
        raise ConfigError(f"unknown algo '{cfg.algo}'; accepted: {', '.join(ALGORITHMS)}")
    _check_utd(cfg)
    for name in ("total_steps", "buffer_size", "batch_size", "eval_every",
                 "eval_episodes", "episode_length", "chunk_steps"):
        value = getattr(cfg, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ConfigError(f"--{name} must be a positive integer, got {value!r}")
    if cfg.checkpoint_every is not None and (not isinstance(cfg.checkpoint_every, int) or cfg.checkpoint_every <= 0):
        raise ConfigError(f"--checkpoint_every must be a positive integer, got {cfg.checkpoint_every!r}")
    if not isinstance(cfg.start_steps, int) or cfg.start_steps < 0:
        raise ConfigError(f"--start_steps must be a non-negative integer, got {cfg.start_steps!r}")
    if cfg.total_steps < cfg.start_steps:
        raise ConfigError(
            f"--total_steps ({cfg.total_steps}) is below --start_steps ({cfg.start_steps}): "
            "no update would ever run; raise total_steps or lower start_steps"
        )
    if cfg.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {cfg.seed}")
    if not isinstance(cfg.seeds, int) or isinstance(cfg.seeds, bool) or cfg.seeds <= 0:
        raise ConfigError(f"--seeds must be a positive integer, got {cfg.seeds!r}")
    workers = requested_workers(cfg)
    if workers != 1 and (cfg.shard_envs or cfg.loop != "fused"):
        raise ConfigError("--workers runs the fused loop, one unsharded program per worker: "
                          "drop --shard_envs / --loop python, or --workers")
    if cfg.loop not in LOOPS:
        raise ConfigError(f"unknown loop '{cfg.loop}'; accepted: {', '.join(LOOPS)}")
    if cfg.shard_envs and (cfg.seeds > 1 or cfg.sweep):
        raise ConfigError("--shard_envs splits one run's env batch over devices; a batch of runs (--seeds, --sweep) "
                          "is split over devices by runs already: drop --shard_envs")
    if cfg.shard_envs and cfg.loop != "fused":
        raise ConfigError(f"--shard_envs needs --loop fused (the --loop {cfg.loop} reference is not sharded)")
    _check_beta(cfg)
    if not 0.0 <= cfg.dropout < 1.0:
        raise ConfigError(f"--dropout must be in [0, 1), got {cfg.dropout}")
    if not 0.0 <= cfg.gamma < 1.0:
        raise ConfigError(f"--gamma must be in [0, 1), got {cfg.gamma}")
    if not 0.0 <= cfg.polyak < 1.0:
        raise ConfigError(f"--polyak must be in [0, 1), got {cfg.polyak}")
    for name in ("critic_lr", "actor_lr", "alpha_lr", "init_alpha"):
        value = getattr(cfg, name)
        if not (value > 0 and math.isfinite(value)):
            raise ConfigError(f"--{name} must be a finite number > 0, got {value}")
    if cfg.target_entropy is not None and not math.isfinite(cfg.target_entropy):
        raise ConfigError(f"--target_entropy must be finite, got {cfg.target_entropy}")
    if cfg.quantile_drop is not None and (not isinstance(cfg.quantile_drop, int) or isinstance(cfg.quantile_drop, bool)
                                          or not 0 <= cfg.quantile_drop < NUM_QUANTILES):
        raise ConfigError(f"--quantile_drop must be an integer in [0, {NUM_QUANTILES}), got {cfg.quantile_drop!r}")
    if not cfg.hidden or any((not isinstance(w, int)) or w <= 0 for w in cfg.hidden):
        raise ConfigError(f"--hidden must be positive layer widths, got {cfg.hidden}")
