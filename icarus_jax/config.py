"""Training configuration: one frozen dataclass, its validation, and the named presets.

Presets are instances (`PRESETS[name]`); the CLI overrides fields with `dataclasses.replace`.
The resolved config is saved as JSON beside every checkpoint, and `config_hash` names it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import Any

from icarus_jax.errors import ConfigError, field_checker


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    # run
    total_steps: int = 400_000_000  # env steps over all envs
    seed: int = 0  # draws the initial parameters, the env batch and every course, wind and action sample
    # environment
    num_envs: int = 8192  # races run in parallel
    action_mode: str = "ctbr"  # "ctbr" (collective thrust + body rates) or "motors"
    stages: str = "generalist"  # named stage set (envs.stages)
    track: str = ""  # a built-in track name or track file: a final stage on it after the stages
    max_episode_steps: int = 1000  # control steps (50 Hz)
    # curriculum decision (each stage's threshold and window: envs.stages)
    promotion_check: str = "iteration"  # "iteration": one test per iteration; "step": every env step
    promotion_window_per_env: float = 1.0  # windows hold >= this x num_envs outcomes (0: the stage's)
    demotion_threshold: float = 0.05  # a full window below this success rate demotes (0: never)
    demotion_patience: float = 10.0  # windows of a stage's own episodes before it can demote
    stage_mix: float = 0.0  # fraction of reset-pool starts drawn from earlier stages
    start_along: float = 0.5  # fraction of reset-pool starts placed before a random later gate
    limits_fraction: float = 0.0  # fraction of episodes with dynamics and mean wind at the stage's limits (random_max's conditions)
    ramp_rungs: int = 4  # rungs of each later stage's difficulty ramp from the previous stage (0: none)
    ramp_threshold: float = 1.0  # window success that climbs a rung below the stage's own values (or the stage's threshold, if lower)
    start_stage: int = 0  # the curriculum stage training starts in (negative: from the last, -1 the last)
    init: str = ""  # start from this policy's parameters (a run, policy folder, checkpoint or "pretrained")
    # PPO
    unroll_length: int = 32  # env steps per env per iteration
    num_minibatches: int = 32  # gradient steps per epoch (each on 1/this of the iteration's samples)
    update_epochs: int = 4  # passes over the iteration's samples
    learning_rate: float = 3e-4  # Adam
    lr_schedule: str = "constant"  # "constant" or "linear" (to 0 at total_steps)
    gamma: float = 0.99  # discount per control step
    gae_lambda: float = 0.95  # GAE's lambda
    clip_eps: float = 0.2  # PPO's ratio clip
    ent_coef: float = 0.005  # entropy bonus weight
    vf_coef: float = 0.5  # value loss weight
    max_grad_norm: float = 0.5  # global gradient-norm clip
    hidden: tuple[int, ...] = (256, 256)  # tanh MLP widths of the policy and the value network
    init_log_std: float = -0.5  # initial log std of the policy's Gaussian (before the tanh squash)
    reward_scale: float = 1.0  # rewards are multiplied by this before GAE
    stall_penalty: float = 0.0  # x a zero-speed crash's penalty when the gate-time budget expires
    bonus_form: str = "rate"  # proximity and heading bonuses: "rate" (the seed's) or "potential"
    normalize_advantage: bool = True  # advantages to zero mean, unit std per minibatch
    # host loop
    iterations_per_chunk: int = 10  # train iterations per compiled call (one progress update)
    checkpoint_every_chunks: int = 10  # a checkpoint every this many chunks (and at the end or a stop)
    keep_checkpoints: int = 3  # newest checkpoints kept
    eval_every_chunks: int = 5  # 0 disables periodic Track Alpha evaluation
    eval_episodes: int = 100  # episodes per evaluation set (benchmark and each validation set)
    devices: str = "1"  # "1" or "all": shard the env batch over local devices

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.steps_per_iteration // self.num_minibatches

    @property
    def min_promotion_window(self) -> int:
        """Outcomes every stage's window holds at least (`promotion_window_per_env` x num_envs)."""
        return int(math.ceil(self.promotion_window_per_env * self.num_envs))

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.total_steps // self.steps_per_iteration))

    @property
    def num_chunks(self) -> int:
        """Compiled chunks the run trains: whole chunks (one compiled shape), so the last one may
        go past `total_steps` (`env_steps_run`)."""
        return -(-self.num_iterations // self.iterations_per_chunk)

    @property
    def iterations_run(self) -> int:
        """Iterations the run trains: `num_chunks` whole chunks of `iterations_per_chunk`."""
        return self.num_chunks * self.iterations_per_chunk

    @property
    def env_steps_run(self) -> int:
        """Env steps the run trains: `iterations_run` iterations."""
        return self.iterations_run * self.steps_per_iteration

    def validate(self) -> "TrainConfig":
        """Raise ConfigError naming the first bad field and its allowed range (the fields that
        depend on the stage set: `envs.stages.stages_for`)."""
        need = field_checker(self)

        need(self.total_steps > 0, "total_steps", "> 0")
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.action_mode in ("ctbr", "motors"), "action_mode", "'ctbr' or 'motors'")
        need(self.max_episode_steps >= 1, "max_episode_steps", ">= 1")
        need(self.promotion_check in ("iteration", "step"), "promotion_check", "'iteration' or 'step'")
        need(0 <= self.promotion_window_per_env <= 64, "promotion_window_per_env", "in [0, 64]")
        # The stage set's name and the demotion threshold against its promotion thresholds are
        # checked where the stages are looked up (envs.stages.stages_for): the core knows no stages.
        need(0 <= self.demotion_threshold < 1, "demotion_threshold", "in [0, 1) (0 disables)")
        need(1 <= self.demotion_patience <= 1000, "demotion_patience", "in [1, 1000] windows")
        need(0 <= self.stage_mix <= 0.9, "stage_mix", "in [0, 0.9]")
        need(0 <= self.start_along <= 0.9, "start_along", "in [0, 0.9]")
        need(0 <= self.limits_fraction <= 1, "limits_fraction", "in [0, 1]")
        need(0 <= self.ramp_rungs <= 16, "ramp_rungs", "in [0, 16] (0: no ramp)")
        need(0 < self.ramp_threshold <= 1, "ramp_threshold", "in (0, 1]")
        need(-64 <= self.start_stage < 64, "start_stage", "a stage index (negative counts from the last stage)")
        need(self.unroll_length >= 1, "unroll_length", ">= 1")
        need(self.num_minibatches >= 1, "num_minibatches", ">= 1")
        need(self.steps_per_iteration % self.num_minibatches == 0, "num_minibatches",
             f"a divisor of num_envs*unroll_length={self.steps_per_iteration}")
        need(self.update_epochs >= 1, "update_epochs", ">= 1")
        need(0 < self.learning_rate < 1, "learning_rate", "in (0, 1)")
        need(self.lr_schedule in ("constant", "linear"), "lr_schedule", "'constant' or 'linear'")
        need(0 < self.gamma <= 1, "gamma", "in (0, 1]")
        need(0 <= self.gae_lambda <= 1, "gae_lambda", "in [0, 1]")
        need(0 < self.clip_eps < 1, "clip_eps", "in (0, 1)")
        need(self.ent_coef >= 0, "ent_coef", ">= 0")
        need(self.vf_coef >= 0, "vf_coef", ">= 0")
        need(self.max_grad_norm > 0, "max_grad_norm", "> 0")
        need(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "hidden",
             "one or more positive layer widths, e.g. 256,256")
        need(-5 <= self.init_log_std <= 1, "init_log_std", "in [-5, 1]")
        need(self.reward_scale > 0, "reward_scale", "> 0")
        need(0 <= self.stall_penalty <= 10, "stall_penalty", "in [0, 10] (0: stalling is free)")
        need(self.bonus_form in ("rate", "potential"), "bonus_form", "'rate' or 'potential'")
        need(self.iterations_per_chunk >= 1, "iterations_per_chunk", ">= 1")
        need(self.checkpoint_every_chunks >= 1, "checkpoint_every_chunks", ">= 1")
        need(self.keep_checkpoints >= 1, "keep_checkpoints", ">= 1")
        need(self.eval_every_chunks >= 0, "eval_every_chunks", ">= 0 (0 disables)")
        need(1 <= self.eval_episodes <= 10_000, "eval_episodes", "in [1, 10000]")
        need(self.devices == "all" or (self.devices.isdigit() and int(self.devices) >= 1), "devices",
             "'all' or a positive device count")
        return self

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown config field(s) {', '.join(unknown)}")
        data = dict(data)
        if "hidden" in data:
            data["hidden"] = tuple(data["hidden"])
        return cls(**data)


# config.json's key beside the fields: what each --resume changed, in order.
OVERRIDE_HISTORY = "resume_overrides"


def split_run_config(doc: dict[str, Any]) -> tuple["TrainConfig", list]:
    """A run's config.json document as (its config, unvalidated, and its resume-override history);
    raises ConfigError or TypeError for a document that is no config."""
    doc = dict(doc)
    history = doc.pop(OVERRIDE_HISTORY, [])
    return TrainConfig.from_json(doc), history if isinstance(history, list) else []


# On --resume a flag may change these fields: none changes a shape or a structure in the
# TrainState, so the run continues from its checkpoint (a longer run, another learning rate or
# schedule end, other cadences). train.loop.apply_resume_overrides applies them.
RESUME_OVERRIDABLE = frozenset({
    "total_steps", "max_episode_steps", "update_epochs", "learning_rate", "gamma", "gae_lambda",
    "clip_eps", "ent_coef", "vf_coef", "max_grad_norm", "reward_scale", "stall_penalty",
    "normalize_advantage", "bonus_form", "start_along", "limits_fraction", "ramp_threshold",
    "checkpoint_every_chunks", "keep_checkpoints", "eval_every_chunks", "eval_episodes", "devices",
    "promotion_check", "demotion_threshold", "demotion_patience", "stage_mix"})
# Fixed for the life of a run, each with the reason a resume refuses to change it.
RESUME_FIXED = {
    "seed": "it only draws the initial state, which the checkpoint already holds",
    "num_envs": "it sets the env batch's shape in the training state",
    "action_mode": "it changes what the policy's outputs mean",
    "stages": "the curriculum state belongs to its stage set",
    "track": "the curriculum state belongs to its stage set, the track's stage last",
    "unroll_length": "it sets the rollout's shape and the env steps per iteration",
    "num_minibatches": "it sets the minibatch shapes and the learning-rate schedule's step count",
    "lr_schedule": "it changes the optimizer state's structure",
    "hidden": "it sets the network's parameter shapes",
    "init_log_std": "it only sets the initial policy, which the checkpoint already holds",
    "iterations_per_chunk": "it sets the compiled chunk, whose boundaries checkpoints fall on",
    "promotion_window_per_env": "it sets the curriculum window's shape in the training state",
    "ramp_rungs": "the curriculum state's rung belongs to its ramp",
    "start_stage": "it only sets the initial curriculum, which the checkpoint already holds",
    "init": "it only sets the initial parameters, which the checkpoint already holds",
}


def jsonable_config(config: Any) -> Any:
    """A config as JSON data: a dataclass (TrainConfig, a stage) as its dict, anything else as is."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return config


def config_hash(config: Any) -> str:
    """The one short stable hash of a config (a TrainConfig, another dataclass or a JSON-able
    mapping): names a run's settings in results.json and a policy's in the eval JSON, so a run and
    an evaluation of its policy (whose policy.json holds the same dict) get the same hash."""
    blob = json.dumps(jsonable_config(config), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


PRESETS: dict[str, TrainConfig] = {
    # Thousands of parallel envs: the fast path on a GPU; on a CPU `resolve_for_backend` shrinks
    # the batch so the same command still learns stage 0 in minutes. On the GPU it trains the
    # `generalist` stage set with 32 minibatches and evaluates every 5 chunks (13M env steps):
    # BENCHMARKS.md, "The GPU default": 6 of 6 seeds S against 8 of 10 with the seed's stages and 8
    # minibatches, earlier, on wider courses and with faster laps. It trains 400M env steps: laps
    # keep shortening long after the first S (seeds 0-2 on one H100: 3.98-4.16 s at 209M, 3.49-3.70
    # s for best/ at 400M, every evaluation S from 104M on; BENCHMARKS.md, "Racing pressure").
    "default": TrainConfig(),
    # The seed's PPO_KWARGS exactly: 10 envs x 2048 steps, batch 64, 10 epochs, lr 3e-4,
    # gamma 0.99, lambda 0.95, clip 0.2, ent 0.01, [256, 256].
    "seed": TrainConfig(
        total_steps=6_000_000, num_envs=10, unroll_length=2048, num_minibatches=320,
        update_epochs=10, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, clip_eps=0.2,
        ent_coef=0.01, max_grad_norm=0.5, hidden=(256, 256), iterations_per_chunk=1,
        checkpoint_every_chunks=10, eval_every_chunks=25,
        # the seed's curriculum: its stages, 100-episode windows tested at every env step, no
        # demotion, no difficulty ramp, every episode from the course start, the seed's rewards
        stages="seed", promotion_check="step", promotion_window_per_env=0.0, demotion_threshold=0.0,
        stage_mix=0.0, ramp_rungs=0, start_along=0.0, bonus_form="rate", stall_penalty=0.0),
    # Tiny: finishes in about a minute on a 2-core CPU (tests, CI, the notebook's CI run).
    "smoke": TrainConfig(
        total_steps=64 * 16 * 40, num_envs=64, unroll_length=16, num_minibatches=4, update_epochs=2,
        learning_rate=1e-3, hidden=(64, 64), iterations_per_chunk=10, checkpoint_every_chunks=2,
        eval_every_chunks=0, eval_episodes=8, max_episode_steps=400, stages="default"),
}

# The CPU form of the default preset, sized to end within 20 minutes on a 2-core CPU: 8
# minibatches (BENCHMARKS.md, learning reliability: seeds 0-2 first graded S on Track Alpha at
# 9.8M steps each; with 4 minibatches at 11.5-14.7M), and a periodic evaluation every 40 chunks
# (1.6M steps) so that best/ exists and can catch the first S. It trains the GPU's `generalist`
# stages: they reach the fourth stage at about 8M steps on this CPU, and their best/ flew more
# held-out random courses than the seed's three stages did. Its networks are (128, 128), not the
# seed's (256, 256): on a 2-core CPU the PPO update is most of an iteration, and the narrower
# networks train 1.9-2.2x as many env steps per second; with them, 24M steps instead of 16M (best/
# of 16M flew 97.3-97.7% of held-out random courses, of 24M 98.7-100%) still end sooner.
CPU_DEFAULT_OVERRIDES: dict[str, Any] = dict(num_envs=256, unroll_length=32, num_minibatches=8,
                                             update_epochs=4, iterations_per_chunk=5,
                                             checkpoint_every_chunks=10, eval_every_chunks=40,
                                             total_steps=24_000_000, hidden=(128, 128))


def resolve_for_backend(config: TrainConfig, preset: str, backend: str,
                        explicit: set[str]) -> TrainConfig:
    """The default preset on a CPU gets CPU-sized batches and networks, except fields the user
    set (a run started from a policy gets that policy's network: `train.cli.config_from_args`)."""
    if preset != "default" or backend != "cpu":
        return config
    return dataclasses.replace(config, **{k: v for k, v in CPU_DEFAULT_OVERRIDES.items() if k not in explicit})
