"""Experiment configuration: one dataclass per component, composed, read from TOML, validated once.

A config file mirrors :class:`ExperimentConfig`: top-level keys (``seed``) and one table per
component (``[env]``, ``[qdrl]``, ``[rollout]``, ``[td3]``, ``[replay]``, ``[archive]``,
``[tracking]``). Every field carries its help text in ``metadata["help"]``, which
``qdray keys`` prints, so the documentation of a key cannot drift from the key.

All validation happens here, before any work starts: a bad file or override raises
:class:`ConfigError` with one line that names the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from qdray.archive import ArchiveConfig
from qdray.rollout import RANDOM_KINDS
from qdray.td3 import BATCH_MODES, NOVELTY_SHAPINGS, REWARD_SHAPINGS, TD3Config


class ConfigError(ValueError):
    """A configuration value that is not allowed; the message names the key."""


def _help(text: str, **kwargs: Any) -> Any:
    return field(metadata={"help": text}, **kwargs)


@dataclass(frozen=True)
class Variant:
    """What a variant of Table 1 trains and how it picks the next generation."""

    quality_fraction: float  # share of the generation trained on the environment reward
    pareto: (
        bool  # True: select from the archive's Pareto fronts; False: the updated generation goes on
    )


#: The variants' names (Table 1's rows), written here only.
QD_TD3, D_TD3_PARETO, D_TD3, Q_TD3_PARETO, Q_TD3 = (
    "qd-td3",
    "d-td3-pareto",
    "d-td3",
    "q-td3-pareto",
    "q-td3",
)
VARIANTS: dict[str, Variant] = {
    QD_TD3: Variant(quality_fraction=0.5, pareto=True),
    D_TD3_PARETO: Variant(quality_fraction=0.0, pareto=True),
    D_TD3: Variant(quality_fraction=0.0, pareto=False),
    Q_TD3_PARETO: Variant(quality_fraction=1.0, pareto=True),
    Q_TD3: Variant(quality_fraction=1.0, pareto=False),
}

#: The evolution-strategy family (Table 2's other rows), run by qdray.es: plain ES (Salimans et
#: al. 2017), NS-ES, NSR-ES and NSRA-ES (Conti et al. 2018), ME-ES (Colas et al. 2020).
ES, NS_ES, NSR_ES, NSRA_ES = "es", "ns-es", "nsr-es", "nsra-es"
ME_ES_EXPLORE, ME_ES_EXPLOIT, ME_ES_EXPLORE_EXPLOIT = (
    "me-es-explore",
    "me-es-exploit",
    "me-es-explore-exploit",
)
ME_ES_VARIANTS = (ME_ES_EXPLORE, ME_ES_EXPLOIT, ME_ES_EXPLORE_EXPLOIT)
ES_VARIANTS = (ES, NS_ES, NSR_ES, NSRA_ES, *ME_ES_VARIANTS)
ES_FITNESS = ("return", "final")
NOVELTY_DISTANCES = ("auto", "euclidean", "squared")
#: The ES family's policy: the ME-ES code's network, or QD-TD3's actor (qdray.es.evaluate).
ES_POLICIES = ("me-es", "td3-actor")
#: What the ES gradient's sum is divided by: the pairs n (the ME-ES code) or the episodes 2n.
ES_GRADIENT_DIVISORS = ("pairs", "episodes")
#: The novelty that draws the next policy to move (an NS-ES member, an ME-ES explore cell).
ES_SELECTION_NOVELTIES = ("stored", "current")
#: ME-ES exploit's value of a cell.
ES_EXPLOIT_VALUES = ("best_train", "launch_max")
#: Which env steps of an ES run qdrl.max_env_steps counts.
ES_BUDGET_COUNTS = ("perturbations", "total")
#: The values an ES run took before these knobs: a checkpoint's (or a sweep's) config written by
#: such a qdray names none of them, and gets these back (load_config_text), so that it goes on as
#: it began. The same as --set flags: docs/design.md, "The evolution-strategy family".
ES_BEFORE_ME_ES_CODE = {
    "policy": "td3-actor",
    "obs_norm": False,
    "action_noise": 0.0,
    "gradient_divisor": "episodes",
    "novelty_distance": "auto",
    "selection_novelty": "current",
    "exploit_value": "launch_max",
    "budget_count": "total",
}

SELECTION_QUALITY = ("discounted", "undiscounted", "final")
ARCHIVE_EPISODES = ("noisy", "noiseless")
# The rules that split the selection into two disjoint halves, as the paper does, first; then
# qdray's extensions, which may give a member both roles (selection.deal_roles).
PARTITION_RULES = ("random", "novelty_half")
ROLE_ASSIGNMENTS = (*PARTITION_RULES, "by_novelty", "by_score")
POINT_MAZE_REWARDS = ("distance", "squared")
NOVELTY_REFERENCES = ("archive", "visited", "buffer")
NOVELTY_TRANSFORMS = ("linear", "log")


@dataclass
class EnvConfig:
    id: str = _help(
        "environment id: qdray/PointMaze-v0 or qdray/AntMaze-v0", default="qdray/PointMaze-v0"
    )
    reward: str = _help(
        "POINT-MAZE step reward: 'distance' (minus the distance to the goal, fits the paper's "
        "Table 1) or 'squared' (minus the squared distance, as the paper's text writes it)",
        default="distance",
    )
    max_episode_steps: int = _help(
        "ANT-MAZE episode length; 0: the spec's 3000. Shorter episodes are for quick runs only "
        "(POINT-MAZE keeps its 200)",
        default=0,
    )


@dataclass
class QDRLConfig:
    variant: str = _help(
        "one of "
        + ", ".join(VARIANTS)
        + "; or of the ES family (qdray.es, settings es.*): "
        + ", ".join(ES_VARIANTS),
        default=QD_TD3,
    )
    n_actors: int = _help(
        "population size N (Table 3: 4 for POINT-MAZE, 20 for ANT-MAZE)", default=4
    )
    gradient_steps_ratio: float = _help(
        "gradient steps per env step of the previous evaluation (Table 3); 0: none, the "
        "policies stay as initialised (the floor of untrained policies, make ant-maze-floor)",
        default=1.0,
    )
    max_env_steps: int = _help(
        "env-step budget of the run (evaluation episodes counted)", default=200_000
    )
    stop_at_goal: bool = _help(
        "end the run before its budget once a policy has reached the goal (an archive episode "
        "ended in it), to measure the steps to the goal; a resume keeps it (qdray run "
        "--stop-at-goal sets it)",
        default=False,
    )
    selection_quality: str = _help(
        "quality score of an archive member for the Pareto selection and the better-return rule: "
        "'discounted' (Appendix B) or 'undiscounted' episode return, or 'final': the last "
        "step's reward (minus the final distance to the goal)",
        default="discounted",
    )
    role_assignment: str = _help(
        "which selected members train in which role when a generation has both (QD-TD3). The "
        "paper's halves are disjoint, and these rules keep them so: 'novelty_half' (the most "
        "novel half to diversity, the rest to quality; chosen by measurement, docs/results.md), "
        "'random' (the selection shuffled and dealt). qdray's extensions, where a member may "
        "train in both roles and another in none: 'by_novelty' (diversity gets the most novel, "
        "quality any of the selected at random), 'by_score' (each role the "
        "members best at it)",
        default="novelty_half",
    )
    novelty_reference: str = _help(
        "what a transition's novelty reward is measured against: 'archive' (the archive's final "
        "outcomes, as the paper does); qdray's own: 'buffer' (a uniform sample of "
        "qdrl.reference_size outcomes of the replay buffer, drawn afresh each update phase, so "
        "that a place visited often is less novel) or 'visited' (one outcome "
        "per visited cell of side qdrl.visited_cell, from every evaluation episode's steps, "
        "each cell counted once however often it is visited); see docs/design.md",
        default="archive",
    )
    reference_size: int = _help(
        "outcomes of the replay buffer in the 'buffer' novelty reference (all, when it holds "
        "fewer)",
        default=10_000,
    )
    visited_cell: float = _help(
        "side of a cell of the 'visited' novelty reference, in outcome units (POINT-MAZE's arena "
        "is 2 wide)",
        default=0.02,
    )
    novelty_scale: float = _help(
        "factor on the novelty reward the diversity critic learns (1: the paper's novelty score)",
        default=1.0,
    )
    novelty_transform: str = _help(
        "how the diversity critic's reward follows from the scaled novelty s = novelty_scale x "
        "novelty: 'linear' (s itself, the paper) or qdray's 'log' (log(1 + s): the same order "
        "of states, over a range a critic can fit; the buffer's novelty spans four orders of "
        "magnitude on POINT-MAZE, see docs/design.md)",
        default="linear",
    )


@dataclass
class RolloutConfig:
    action_noise: float = _help(
        "std of the Gaussian noise added to the policy's [-1, 1] output in evaluation episodes "
        "(TD3's exploration, 0.1; the paper adds none of its own)",
        default=0.1,
    )
    noise_correlation: float = _help(
        "correlation in time of that noise, an AR(1) (Ornstein-Uhlenbeck) coefficient in [0, 1): "
        "0 draws it afresh every step (TD3); its std stays action_noise",
        default=0.0,
    )
    noise_exponent: float = _help(
        "colour of that noise instead: beta > 0 draws each episode's noise as Gaussian noise "
        "with a 1 / f^beta power spectrum along its steps, per actor and action coordinate, std "
        "rollout.action_noise (the colorednoise package): 1 is pink noise, which beat white and "
        "Ornstein-Uhlenbeck noise across continuous-control tasks (Eberhard et al., ICLR 2023, "
        "'Pink Noise Is All You Need'), 2 red; 0, TD3's and the paper's: white, or AR(1) with "
        "rollout.noise_correlation (qdray's knob; not combined with noise_correlation)",
        default=0.0,
    )
    archive_episode: str = _help(
        "which episode gives the archive its return and outcome: 'noisy' (the episode that "
        "collects the transitions, as the paper has it) or 'noiseless' (a separate episode "
        "without noise, whose transitions are stored as well and whose steps count)",
        default="noisy",
    )
    warmup_rounds: int = _help(
        "rounds of random-action episodes played before the initial population's, one episode "
        "per actor each round, whose transitions fill the replay buffer (not the archive): "
        "their env steps count toward the budget but earn no gradient steps, as in TD3's "
        "reference code's random start; 0, the paper's (Algorithm 2 fills the buffer with the "
        "initial population's episodes alone)",
        default=0,
    )
    warmup_actions: str = _help(
        "what a warm-up episode plays: 'held' (each torque drawn at -1 or +1 and held 20 steps, "
        "which moves the ant where independent draws cancel) or 'uniform' (every action drawn "
        "from U(-1, 1), TD3's reference code's) or 'sine' (each torque a sinusoid of amplitude "
        "1 with its own period, 20-80 steps, 0.5-2 Hz on ANT-MAZE, and phase: periodic torques, "
        "as a gait has)",
        default="held",
    )


@dataclass
class ReplayConfig:
    capacity: int = _help(
        "replay buffer size (Table 3: 1e6 POINT-MAZE, 5e5 ANT-MAZE)", default=1_000_000
    )


@dataclass
class ESConfig:
    """The ES family's settings (qdrl.variant one of ES_VARIANTS); the defaults are the ES, NS-ES
    and ME-ES papers' public code's, where they give one."""

    pairs: int = _help(
        "mirrored perturbation pairs an iteration (each plays theta + sigma eps and theta - sigma "
        "eps): 5000, the ME-ES paper's 10,000 episodes a generation",
        default=5000,
    )
    batch_pairs: int = _help(
        "pairs a worker steps together, one vectorised env and one batched policy inference for "
        "their 2 x batch_pairs episodes (the unit of work; es.pairs must be a multiple of it)",
        default=500,
    )
    policy: str = _help(
        "the policy: 'me-es', the ME-ES code's (td3.actor_hidden hidden layers, tanh after "
        "every layer, the output too; weights normc-initialised at es.init_scale, biases 0), or "
        "'td3-actor', QD-TD3's actor (ReLU hidden layers, tanh output, PyTorch's initialisation)",
        default="me-es",
    )
    init_scale: float = _help(
        "es.policy 'me-es': each unit's incoming weights start as a Gaussian draw scaled to "
        "this norm (the ME-ES code's normc, 0.01)",
        default=0.01,
    )
    obs_norm: bool = _help(
        "observations normalised by the run's running statistics, (s - mean) / std with std "
        "at least 0.1 (the ME-ES code's); the statistics grow from the perturbations' "
        "episodes after each generation and are checkpointed; each archived policy keeps the "
        "ones it was evaluated with",
        default=True,
    )
    obs_stats_prob: float = _help(
        "es.obs_norm: the chance that a perturbation's episode adds its observations to the "
        "statistics (0.01, the ME-ES code's)",
        default=0.01,
    )
    action_noise: float = _help(
        "std of the Gaussian noise added to every action of the perturbations' episodes (0.01, "
        "the ME-ES code's); the mean's evaluation plays without",
        default=0.01,
    )
    gradient_divisor: str = _help(
        "the gradient is sum_i (w_i+ - w_i-) eps_i over the number of 'pairs' n (the ME-ES "
        "code) or of 'episodes' 2n (the NS-ES code); the weight decay is added after, so this "
        "sets their ratio",
        default="pairs",
    )
    budget_count: str = _help(
        "the env steps qdrl.max_env_steps counts: the 'perturbations' (the ME-ES code's count "
        "of sampled steps) or the 'total', the mean's evaluations included; both are logged",
        default="perturbations",
    )
    sigma: float = _help("noise standard deviation (0.02 in the ES codes)", default=0.02)
    lr: float = _help("Adam step size on the mean (0.01 in the ES codes)", default=0.01)
    l2coeff: float = _help(
        "weight decay: the optimiser descends -g + l2coeff theta (0.005 in the ES codes)",
        default=0.005,
    )
    noise_table_size: int = _help(
        "float32 numbers in the shared noise table (the ES codes: 250,000,000, 1 GB; qdray's "
        "default 25,000,000 holds 10,000 distinct offsets of an ANT-MAZE policy)",
        default=25_000_000,
    )
    noise_seed: int = _help("seed of the noise table, the same on every worker", default=42)
    eval_episodes: int = _help(
        "episodes of the updated mean each iteration; their mean outcome joins the novelty "
        "archive, their mean fitness is its performance (30 in the ME-ES code)",
        default=30,
    )
    overlap_eval: bool = _help(
        "play the updated mean's evaluation episodes in the same batch as the next iteration's "
        "perturbations, when the next iteration moves the same mean with no draw before its "
        "offsets (ES, an NS-family run of one member, an ME-ES block with generations left): "
        "the same numbers, without a serial 200-step rollout an iteration",
        default=True,
    )
    fitness: str = _help(
        "an episode's fitness: 'return' (the sum of its rewards) or 'final' (its last reward: "
        "minus the final distance to the goal, the ME-ES code's ANT-MAZE fitness)",
        default="return",
    )
    k: int = _help(
        "nearest neighbours of the novelty (10 in the NS-ES and ME-ES codes)", default=10
    )
    novelty_distance: str = _help(
        "novelty: the mean 'squared' distance to the k nearest (the ME-ES code, every variant) "
        "or the mean 'euclidean' one (the NS-ES code); 'auto': NS-ES, NSR-ES and NSRA-ES "
        "euclidean, ME-ES squared",
        default="squared",
    )
    selection_novelty: str = _help(
        "the novelty that draws the next policy to move: 'stored' (the ME-ES code's): an NS "
        "member's is the mean novelty of its evaluation's episodes, computed when it was "
        "evaluated (10 for the starting members), an ME-ES explore cell's that of its elite "
        "against the archive before the last evaluated outcome joined it, its own zero distance "
        "left out; 'current': against the whole archive now, the member's own outcome in it",
        default="stored",
    )
    exploit_value: str = _help(
        "ME-ES exploit's value of a cell: 'best_train' (the ME-ES code's): the best perturbation "
        "fitness of the last generation that set the cell's elite or was launched from it; "
        "'launch_max': the larger of the elite's fitness and the best perturbation of every "
        "block launched from the cell",
        default="best_train",
    )
    meta_population: int = _help(
        "NS-ES, NSR-ES, NSRA-ES: members of the meta-population, each with its own Adam (5 in "
        "the NS-ES code's humanoid runs and the ME-ES code)",
        default=5,
    )
    nsra_initial_weight: float = _help(
        "NSRA-ES: the starting weight of the reward (0.5 in the ME-ES code)", default=0.5
    )
    nsra_delta: float = _help("NSRA-ES: the weight's step (0.05)", default=0.05)
    nsra_patience: int = _help(
        "NSRA-ES: iterations without improvement before the weight goes down (20)", default=20
    )
    nsra_increase_ratio: float = _help(
        "NSRA-ES: an improvement beats the best score by this share of its magnitude (0.1)",
        default=0.1,
    )
    grid_bins: int = _help(
        "ME-ES: grid cells per outcome dimension over es.grid_bounds (10, the ME-ES code's "
        "ANT-MAZE grid)",
        default=10,
    )
    grid_bounds: tuple[tuple[float, ...], ...] = _help(
        "ME-ES: the grid's [low, high] per outcome dimension, outcomes outside in the edge "
        "cells; empty: the env's (ANT-MAZE [-40, 40] on both, the ME-ES code's; POINT-MAZE its "
        "arena)",
        default=(),
    )
    cell_generations: int = _help(
        "ME-ES: consecutive generations spent from one selected cell, with one Adam (10)",
        default=10,
    )


@dataclass
class TrackingConfig:
    experiment: str = _help("MLflow experiment name", default="qdray-point-maze")
    run_name: str = _help("MLflow run name; empty: variant and seed", default="")
    enabled: bool = _help("log to MLflow", default=True)
    flush_every_s: float = _help("seconds between metric flushes to the store", default=5.0)
    coverage_every: int = _help(
        "iterations between coverage maps logged as artifacts (coverage/iteration_NNNNNN.png); "
        "0: only the final one",
        default=25,
    )
    log_episode: bool = _help(
        "ANT-MAZE: log an animated GIF of the best archive member's episode, seen from above "
        "(episode.gif; needs an offscreen OpenGL context, EGL or OSMesa, else it is skipped)",
        default=True,
    )
    log_checkpoint: bool = _help(
        "log the final checkpoint (archive with parameters, replay buffer, critics) as an "
        "artifact; it is large on ANT-MAZE (the archive's parameters)",
        default=True,
    )


@dataclass
class CheckpointConfig:
    every: int = _help("iterations between checkpoints; 0: only at the end", default=10)
    dir: str = _help(
        "folder for checkpoints, one subfolder per run (relative paths: to the working folder)",
        default="checkpoints",
    )


def _env_threads() -> int:
    """``runtime.torch_threads``'s default: ``QDRAY_TORCH_THREADS``, else 0."""
    text = os.environ.get("QDRAY_TORCH_THREADS", "0")
    try:
        return int(text)
    except ValueError:
        raise ConfigError(
            f"QDRAY_TORCH_THREADS: expected a whole number of threads, got {text!r}"
        ) from None


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


BACKENDS = ("ray", "local")
LEARNER_BACKENDS = ("auto", "eager", "compile", "cuda_graph")  # qdray.step.BACKENDS


@dataclass
class RuntimeConfig:
    backend: str = _help(
        "'ray': the parameter server, policy workers and archive as Ray actors (embedded local "
        "Ray unless --address or RAY_ADDRESS names a cluster); 'local': all in this process",
        default="ray",
    )
    workers: int = _help(
        "policy workers (Ray backend), each rolling out a slice of the generation", default=1
    )
    cpus: float = _help(
        "CPUs the run's Ray actors share (Ray backend); 0: all of the cluster's. A sweep member "
        "on Ray gets what its sweep reserves for it",
        default=0.0,
    )
    torch_threads: int = _help(
        "torch intra-op threads of the learner; 0: as many as the CPUs the run holds, capped "
        "at the cores the learner's process may use: the policy workers' cores idle while the "
        "learner trains (on Ray runtime.cpus, else the cluster's CPUs; in process runtime.cpus, "
        "else the machine's cores). Two threads against one, compiled step, 2-core machine: "
        "POINT-MAZE 1.17x, ANT-MAZE 1.63x (qdray bench threads). Runs side by side on one "
        "machine (make point-maze-seeds JOBS=2) should set 1: two runs of two threads each on "
        "two cores are 6x slower than two of one (OpenMP's threads spin waiting for each "
        "other). A sweep member in process holds its cpus_per_member. QDRAY_TORCH_THREADS sets "
        "this default (the test suite's is 1, since its files run two at a time)",
        default_factory=_env_threads,
    )
    learner_cpus: float = _help(
        "CPUs the parameter server asks for (Ray backend), where the cluster has them to spare "
        "(its placement; its torch threads are runtime.torch_threads)",
        default=1.0,
    )
    keep_freed_memory: bool = _help(
        "glibc's malloc in the learner's process keeps freed blocks up to 32 MiB for reuse "
        "instead of handing them back to the OS and faulting them in again the next step "
        "(qdray.memory): 2-3x fewer page faults, ANT-MAZE's learner step 1.3x faster with a "
        "shared batch, about 5% with per-actor batches; its resident memory stays at its "
        "peak. false: glibc's defaults",
        default=True,
    )
    max_worker_restarts: int = _help(
        "times a policy worker that dies is restarted (Ray backend); each restart replays the "
        "worker's unfinished episodes from the random state it had at the start of the phase, "
        "so the run's numbers do not change; one more death ends the run",
        default=3,
    )
    learner_backend: str = _help(
        "how the learner's population gradient step runs: 'auto' (the default: 'compile' on a "
        "CPU, 'cuda_graph' on a GPU, where torch.compile works, else 'eager', captured as a "
        "CUDA graph on a GPU, with one line saying why), 'eager' (the step's formulas called "
        "as they are), 'compile' (the same "
        "formulas compiled whole by torch.compile, once per process: its time is the metric "
        "time/compile_s), 'cuda_graph' (compiled and replayed as one CUDA graph a step). "
        "QDRAY_LEARNER_BACKEND sets this default (the test suite runs eagerly unless a test "
        "asks otherwise)",
        default_factory=lambda: os.environ.get("QDRAY_LEARNER_BACKEND", "auto"),
    )
    device: str = _help(
        "where the learner (the parameter server's critics and generation) computes: 'auto' "
        "(a GPU when the parameter server has one: on Ray it asks for one when the cluster has "
        "any), 'cpu', or a torch device such as 'cuda' or 'cuda:1'",
        default="auto",
    )

    def learner_threads(self, cpus: float | None = None) -> int:
        """The learner's torch threads for a run that holds ``cpus`` CPUs (None: a run in this
        process, which holds ``runtime.cpus``, else the cores it may use, at most those cores):
        ``torch_threads``, or with 0 as many as those CPUs, rounded down, at least 1. On Ray
        the parameter server caps it again at its own node's cores."""
        if self.torch_threads:
            return self.torch_threads
        if cpus is None:
            cores = usable_cores()
            cpus = min(self.cpus or cores, cores)
        return max(1, int(cpus))


# Presets: named layers of values between the defaults and a config file. The defaults are the
# paper's (Algorithm 2, Table 3, TD3's own exploration), so "paper" changes nothing; "qdray" holds
# qdray's own choices where the paper is silent, each with its reason (`qdray presets` prints
# them). A file's own keys and --set overrides win over its preset.
PRESETS: dict[str, dict[str, tuple[Any, str]]] = {
    "paper": {},
    "qdray": {
        "rollout.action_noise": (
            0.7,
            "wider exploration than TD3's 0.1: a POINT-MAZE step moves the point at most 0.1",
        ),
        "rollout.archive_episode": (
            "noiseless",
            "the noisy episode explores and fills the buffer; the archive scores each member by "
            "what its policy does without noise, so a return or an outcome that noise alone "
            "made does not steer the selection",
        ),
        "rollout.noise_correlation": (
            0.9,
            "time-correlated noise travels along a corridor instead of dithering in place",
        ),
        "qdrl.role_assignment": (
            "by_novelty",
            "the most novel members keep exploring; the quality half may start anywhere",
        ),
        "qdrl.novelty_reference": (
            "buffer",
            "novelty against a sample of the states the population visited, not the archive's "
            "final outcomes: the start corridor stops paying, and a place stops paying once it "
            "has been visited often",
        ),
        "qdrl.novelty_scale": (
            2500.0,
            "1 / 0.02^2: the diversity reward in units of a 0.02 spacing, about 1 a step, the "
            "size of POINT-MAZE's environment reward",
        ),
    },
}
# qdray's preset with half of Table 3's gradient steps: a value the paper sets, so a preset of its
# own beside "qdray" rather than part of it. A config file that sets the key itself keeps its own
# (ANT-MAZE's files set Table 3's 0.005).
PRESETS["qdray-fast"] = {
    **PRESETS["qdray"],
    "qdrl.gradient_steps_ratio": (
        0.5,
        "half of Table 3's one gradient step per env step: the update phase is 96-97% of a "
        "POINT-MAZE run's time, so a run takes about half as long; what it costs in results, "
        "on the tuning and the confirmation seeds: docs/results.md",
    ),
}

# ANT-MAZE on one machine: the paper's algorithm and environment, sized for one 2-core machine
# and a run of at most 90 minutes alone (docs/results.md, "ANT-MAZE on one machine"); the config
# files experiments/ant_maze/qdray-ant-*.toml are the paper's ANT-MAZE files less these keys.
PRESETS["qdray-ant"] = {
    "qdrl.n_actors": (
        4,
        "Table 3's 20 actors make a population step 4x dearer (105 ms against 25 ms at 256/256, "
        "two threads) and an iteration 60,000 env steps; with 4, as on POINT-MAZE, a 90-minute "
        "run plays hundreds of iterations",
    ),
    "td3.actor_hidden": (
        (128, 128),
        "half of Table 3's 256/256: 4 actors' step costs 8 ms against 25 ms, and the critic's "
        "values converge at the same rate per gradient step at either width (tuning seed 0), "
        "so a 90-minute run takes 3x the gradient steps",
    ),
    "td3.critic_hidden": ((128, 128), "as td3.actor_hidden"),
    "qdrl.gradient_steps_ratio": (
        0.1,
        "20x Table 3's 0.005 (TD3's own is 1): the critic needs tens of thousands of gradient "
        "steps before its values reach the size of ANT-MAZE's returns (the target's lag: "
        "1 / (tau (1 - gamma)) = 20,000 steps), which at 0.005 would be most of a 90-minute "
        "run; at 0.1 the update is three quarters of an iteration and the rollouts still give "
        "hundreds of iterations of selection",
    ),
    "qdrl.max_env_steps": (
        4_000_000,
        "about 70 minutes alone on a 2-core machine (12.5 s an iteration of 12,000 env steps "
        "and 1,200 gradient steps, measured by qdray bench iteration), under 90 with the "
        "machine's drift; 0.7% of the paper's 6e8, 400,000 gradient steps",
    ),
}

# qdray-ant with the two knobs that make TD3 learn to walk on the ant (docs/results.md, "The ant
# walks"): chosen on the tuning seeds 0-2 by the probes of 1,020,000 env steps (100,800 gradient
# steps), Q-TD3 under each; a preset of qdray's own, beside qdray-ant, which stays the paper's
# algorithm sized for one machine.
PRESETS["qdray-ant-walk"] = {
    **PRESETS["qdray-ant"],
    "td3.reward_shaping": (
        "potential",
        "the quality critic learns the progress toward the goal, r + gamma Phi(s') - Phi(s) with "
        "Phi = -distance / (1 - gamma), not minus the distance itself: the same greedy policy "
        "(Ng et al. 1999), but the critic no longer fits a -6,000 offset whose error slope "
        "pins every torque at its bound; the archive and every reported number keep the "
        "paper's reward. Q-TD3 at 1,020,000 env steps: with the noise below, best -25.7, -25.7, "
        "-25.8 on tuning seeds 0-2 (the trap by wall C); alone, -26.0 on seeds 0 and 1; "
        "qdray-ant without it, -57.7 on seed 0 with its torques pinned",
    ),
    "rollout.noise_exponent": (
        1.0,
        "pink exploration noise (Eberhard et al. 2023): the ant's joints filter white noise "
        "away, so the critic never sees a moving ant; with the shaping, Q-TD3 passes -30 at "
        "1.8e5, 4.2e5 and 2.9e5 env steps on tuning seeds 0-2, against 5.2e5 and 5.9e5 on "
        "seeds 0 and 1 with the shaping alone; alone, without the shaping, it does not unpin "
        "Q-TD3 (seed 0: -55.1)",
    ),
    "rollout.action_noise": (
        0.5,
        "the pink noise's std: at TD3's 0.1 coloured noise moves the untrained ant 0.2-0.3 in "
        "an episode, at 0.5 about 1 (results/ant_maze/probes/noise.md)",
    ),
}

# qdray-ant-walk with the diversity critic's reward shaped as the quality critic's is: chosen on
# the tuning seeds 0-2 by probes of QD-TD3 at 1,020,000 env steps against qdray-ant-walk alone
# (docs/results.md, "The ant walks"); a preset of qdray's own, qdray-ant-walk's rows unchanged.
PRESETS["qdray-ant-walk-novelty"] = {
    **PRESETS["qdray-ant-walk"],
    "td3.novelty_shaping": (
        "potential",
        "the diversity critic learns the gain in novelty a step makes, (r_D(s') - r_D(s)) / "
        "(1 - gamma) against the phase's reference, not the novelty itself, a squared distance "
        "of 0.01 to 1e3 maze units whose value it must fit first: under qdray-ant-walk alone "
        "QD-TD3's diversity members stay pinned (seed 0 at 4e6: 69% of torques at the bound, "
        "moved 0.9); with it, QD-TD3 at 1,020,000 env steps covers 0.28, 0.44, 0.28 of the maze on "
        "tuning seeds 0-2 against 0.19, 0.17, 0.16 without, and its ants go up to 59-80 in an "
        "episode against 35-49; all six runs are still in the trap by wall C (-26.0 to -26.3)",
    ),
}

# The paper's algorithm at Table 3's sizes with only those keys of qdray-ant-walk-novelty that
# leave the objective as the paper sets it: a potential-based shaping keeps the optimal policy (Ng
# et al. 1999; the novelty's for the phase's fixed reference) and the noise changes what the
# buffer holds, not what is learned from it. With
# experiments/ant_maze/qd-td3.toml (or q-td3.toml) it shows what the paper's own settings gain
# from them (docs/results.md, "The ant walks").
PAPER_WALK_KEYS = (
    "td3.reward_shaping",
    "td3.novelty_shaping",
    "rollout.noise_exponent",
    "rollout.action_noise",
)
PRESETS["paper-walk"] = {key: PRESETS["qdray-ant-walk-novelty"][key] for key in PAPER_WALK_KEYS}

# ANT-MAZE's ES family at the budget of qdray-ant's QD-TD3 and Q-TD3 rows, so that Table 2's
# question (how far each method gets for the env steps it spends) is asked at a budget one machine
# affords; experiments/ant_maze/qdray-ant-<ES variant>.toml are the ME-ES code's ANT-MAZE files
# (the ES configs of experiments/ant_maze/) less these keys. The ES's own settings (sigma, Adam, the
# ME-ES policy, k, the grid) stay the ME-ES code's.
PRESETS["qdray-ant-es"] = {
    "qdrl.max_env_steps": (
        4_000_000,
        "qdray-ant's budget, the env steps of its QD-TD3 and Q-TD3 rows; counted as the ME-ES "
        "code counts them, the perturbations' (es.budget_count), the mean's evaluations logged "
        "apart and in the total",
    ),
    "es.pairs": (
        24,
        "48 episodes of 3,000 steps a generation, 144,000 env steps, so 28 generations reach 4e6 "
        "(an ME-ES run 2-3 cells of 10 generations, an NS-ES member about 5); the ME-ES code's "
        "5,000 pairs are 3e7 env steps a generation, 7.5 times the whole budget",
    ),
    "es.batch_pairs": (12, "half a generation a chunk: one chunk for each of two workers"),
    "es.eval_episodes": (
        6,
        "the mean's evaluation at an eighth of the perturbations' episodes; the ME-ES code's 30 "
        "would play 90,000 env steps a generation more, 62% of the perturbations'",
    ),
}


@dataclass
class ExperimentConfig:
    preset: str = _help(
        "'paper' (the defaults: everything as the paper defines it), 'qdray' (qdray's own "
        "choices where the paper is silent), 'qdray-fast' (qdray's with half the gradient "
        "steps), 'qdray-ant' (ANT-MAZE sized for one machine), 'qdray-ant-walk' (qdray-ant "
        "with the shaped quality reward and pink noise), 'qdray-ant-walk-novelty' (and the "
        "shaped novelty reward), 'paper-walk' (the paper's algorithm with the two shapings "
        "and the noise only) or 'qdray-ant-es' (ANT-MAZE's ES family at qdray-ant's budget); "
        "`qdray presets` lists them; "
        "the file's own keys and --set win over it",
        default="paper",
    )
    seed: int = _help("root seed; every component gets its own child seed", default=0)
    env: EnvConfig = field(default_factory=EnvConfig)
    qdrl: QDRLConfig = field(default_factory=QDRLConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    archive: ArchiveConfig = field(default_factory=ArchiveConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    es: ESConfig = field(default_factory=ESConfig)

    @property
    def variant(self) -> Variant:
        return VARIANTS[self.qdrl.variant]

    @property
    def is_es(self) -> bool:
        """Whether the run is one of the ES family (qdray.es) rather than QD-RL."""
        return self.qdrl.variant in ES_VARIANTS


# ---------------------------------------------------------------------------------------------
# Reading and checking


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        return f"list of {_type_name(typing.get_args(tp)[0])}"
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Checks ``value`` against the annotation ``tp``; returns it in the field's own type."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list of {_type_name(inner)}, got {value!r}")
        return tuple(_coerce(f"{key}[{i}]", v, inner) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():  # 1e6 in TOML is a float
                return int(value)
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} for {key}")


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix.rstrip(".") or "the top level"
        raise ConfigError(
            f"unknown key '{prefix}{unknown[0]}' (allowed in {where}: {', '.join(fields)})"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        key = prefix + name
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table of keys, got {value!r}")
            kwargs[name] = _build(tp, value, key + ".")
        else:
            if isinstance(value, dict):
                raise ConfigError(f"{key}: expected {_type_name(tp)}, got a table")
            kwargs[name] = _coerce(key, value, tp)
    return cls(**kwargs)


def _check_choice(key: str, value: str, allowed: typing.Iterable[str]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ConfigError(f"{key}: '{value}' is not allowed (allowed: {', '.join(allowed)})")


def _check_positive(key: str, value: float, strict: bool = True) -> None:
    if value <= 0 if strict else value < 0:
        raise ConfigError(f"{key}: must be {'> 0' if strict else '>= 0'}, got {value!r}")


def validate(cfg: ExperimentConfig) -> ExperimentConfig:
    """Checks the values that the types alone do not; raises ConfigError naming the key."""
    from qdray.envs import ENVS  # local: the env registry imports gymnasium

    _check_choice("env.id", cfg.env.id, ENVS)
    _check_choice("env.reward", cfg.env.reward, POINT_MAZE_REWARDS)
    _check_positive("env.max_episode_steps", cfg.env.max_episode_steps, strict=False)
    takes = ENVS[cfg.env.id].config_keys
    if cfg.env.max_episode_steps and "max_episode_steps" not in takes:
        raise ConfigError(f"env.max_episode_steps: {cfg.env.id} does not take it")
    _check_choice("qdrl.variant", cfg.qdrl.variant, (*VARIANTS, *ES_VARIANTS))
    if cfg.is_es:
        _validate_es(cfg)
        return cfg
    _check_choice("qdrl.selection_quality", cfg.qdrl.selection_quality, SELECTION_QUALITY)
    _check_choice("rollout.archive_episode", cfg.rollout.archive_episode, ARCHIVE_EPISODES)
    _check_choice("rollout.warmup_actions", cfg.rollout.warmup_actions, RANDOM_KINDS)
    _check_positive("rollout.warmup_rounds", cfg.rollout.warmup_rounds, strict=False)
    _check_choice("qdrl.role_assignment", cfg.qdrl.role_assignment, ROLE_ASSIGNMENTS)
    _check_choice("preset", cfg.preset, PRESETS)
    _check_choice("qdrl.novelty_reference", cfg.qdrl.novelty_reference, NOVELTY_REFERENCES)
    _check_positive("qdrl.visited_cell", cfg.qdrl.visited_cell)
    _check_positive("qdrl.reference_size", cfg.qdrl.reference_size)
    _check_positive("qdrl.novelty_scale", cfg.qdrl.novelty_scale)
    _check_choice("qdrl.novelty_transform", cfg.qdrl.novelty_transform, NOVELTY_TRANSFORMS)
    _check_choice("td3.batch_mode", cfg.td3.batch_mode, BATCH_MODES)
    _check_positive("qdrl.n_actors", cfg.qdrl.n_actors)
    _check_positive("runtime.cpus", cfg.runtime.cpus, strict=False)
    device = cfg.runtime.device
    if device not in ("auto", "cpu") and not device.startswith("cuda"):
        raise ConfigError(f"runtime.device: 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    q = cfg.variant.quality_fraction
    if 0 < q < 1 and (cfg.qdrl.n_actors * q) != int(cfg.qdrl.n_actors * q):
        raise ConfigError(
            f"qdrl.n_actors: {cfg.qdrl.variant} splits the population half/half, "
            f"so N must be even, got {cfg.qdrl.n_actors}"
        )
    _check_positive("qdrl.gradient_steps_ratio", cfg.qdrl.gradient_steps_ratio, strict=False)
    _check_positive("qdrl.max_env_steps", cfg.qdrl.max_env_steps)
    _check_positive("rollout.action_noise", cfg.rollout.action_noise, strict=False)
    if not 0 <= cfg.rollout.noise_correlation < 1:
        raise ConfigError(
            f"rollout.noise_correlation: must be in [0, 1), got {cfg.rollout.noise_correlation!r}"
        )
    if not 0 <= cfg.rollout.noise_exponent <= 3:
        raise ConfigError(
            f"rollout.noise_exponent: must be in [0, 3], got {cfg.rollout.noise_exponent!r}"
        )
    if cfg.rollout.noise_exponent and cfg.rollout.noise_correlation:
        raise ConfigError(
            "rollout.noise_exponent: coloured noise is not combined with "
            f"rollout.noise_correlation ({cfg.rollout.noise_correlation!r}); set one of them"
        )
    t = cfg.td3
    _check_choice("td3.reward_shaping", t.reward_shaping, REWARD_SHAPINGS)
    if t.reward_shaping != "none" and ENVS[cfg.env.id].state_reward is None:
        raise ConfigError(f"td3.reward_shaping: {cfg.env.id} gives no state reward to shape with")
    _check_choice("td3.novelty_shaping", t.novelty_shaping, NOVELTY_SHAPINGS)
    if t.novelty_shaping != "none" and ENVS[cfg.env.id].state_outcome is None:
        raise ConfigError(
            f"td3.novelty_shaping: {cfg.env.id}'s observation gives no outcome to shape with"
        )
    _check_positive("td3.actor_lr", t.actor_lr, strict=False)
    _check_positive("td3.actor_start_steps", t.actor_start_steps, strict=False)
    _check_positive("td3.saturation_penalty", t.saturation_penalty, strict=False)
    _check_positive("td3.saturation_bound", t.saturation_bound)
    for key in ("lr", "batch_size", "policy_delay", "target_update_interval"):
        _check_positive(f"td3.{key}", getattr(t, key))
    for key in ("target_noise", "target_noise_clip"):
        _check_positive(f"td3.{key}", getattr(t, key), strict=False)
    if not 0 < t.gamma <= 1:
        raise ConfigError(f"td3.gamma: must be in (0, 1], got {t.gamma!r}")
    if not 0 < t.tau <= 1:
        raise ConfigError(f"td3.tau: must be in (0, 1], got {t.tau!r}")
    for key in ("actor_hidden", "critic_hidden"):
        sizes = getattr(t, key)
        if not sizes or any(s <= 0 for s in sizes):
            raise ConfigError(
                f"td3.{key}: must be a non-empty list of positive sizes, got {sizes!r}"
            )
    _check_positive("replay.capacity", cfg.replay.capacity)
    _check_positive("archive.max_size", cfg.archive.max_size)
    _check_positive("archive.threshold", cfg.archive.threshold, strict=False)
    _check_positive("archive.k", cfg.archive.k)
    _check_positive("runtime.torch_threads", cfg.runtime.torch_threads, strict=False)
    _check_positive("runtime.learner_cpus", cfg.runtime.learner_cpus)
    _check_positive("runtime.max_worker_restarts", cfg.runtime.max_worker_restarts, strict=False)
    _check_choice("runtime.backend", cfg.runtime.backend, BACKENDS)
    _check_choice("runtime.learner_backend", cfg.runtime.learner_backend, LEARNER_BACKENDS)
    _check_positive("checkpoint.every", cfg.checkpoint.every, strict=False)
    if not 1 <= cfg.runtime.workers <= cfg.qdrl.n_actors:
        raise ConfigError(
            f"runtime.workers: must be in 1..qdrl.n_actors ({cfg.qdrl.n_actors}), "
            f"got {cfg.runtime.workers}"
        )
    _check_positive("tracking.flush_every_s", cfg.tracking.flush_every_s)
    return cfg


def _validate_es(cfg: ExperimentConfig) -> None:
    """The checks of an ES run (qdray.es): its own section, and the shared keys it reads."""
    e = cfg.es
    for key in ("pairs", "batch_pairs", "sigma", "lr", "noise_table_size", "eval_episodes", "k"):
        _check_positive(f"es.{key}", getattr(e, key))
    for key in ("meta_population", "grid_bins", "cell_generations", "nsra_patience"):
        _check_positive(f"es.{key}", getattr(e, key))
    _check_positive("es.l2coeff", e.l2coeff, strict=False)
    _check_positive("es.nsra_delta", e.nsra_delta, strict=False)
    _check_positive("es.nsra_increase_ratio", e.nsra_increase_ratio, strict=False)
    if not 0 <= e.nsra_initial_weight <= 1:
        raise ConfigError(f"es.nsra_initial_weight: must be in [0, 1], got {e.nsra_initial_weight}")
    if e.pairs % e.batch_pairs:
        raise ConfigError(
            f"es.pairs: must be a multiple of es.batch_pairs ({e.batch_pairs}), got {e.pairs}"
        )
    _check_choice("es.fitness", e.fitness, ES_FITNESS)
    _check_choice("es.novelty_distance", e.novelty_distance, NOVELTY_DISTANCES)
    _check_choice("es.policy", e.policy, ES_POLICIES)
    _check_choice("es.gradient_divisor", e.gradient_divisor, ES_GRADIENT_DIVISORS)
    _check_choice("es.selection_novelty", e.selection_novelty, ES_SELECTION_NOVELTIES)
    _check_choice("es.exploit_value", e.exploit_value, ES_EXPLOIT_VALUES)
    _check_choice("es.budget_count", e.budget_count, ES_BUDGET_COUNTS)
    _check_positive("es.init_scale", e.init_scale)
    _check_positive("es.action_noise", e.action_noise, strict=False)
    if not 0 <= e.obs_stats_prob <= 1:
        raise ConfigError(f"es.obs_stats_prob: must be in [0, 1], got {e.obs_stats_prob}")
    if e.grid_bounds:
        from qdray.envs import ENVS  # local: the env registry imports gymnasium

        dims = ENVS[cfg.env.id].outcome_dim
        if len(e.grid_bounds) != dims or any(len(b) != 2 or not b[0] < b[1] for b in e.grid_bounds):
            raise ConfigError(
                f"es.grid_bounds: expected {dims} pairs [low, high] with low < high (or none: "
                f"the env's), got {[list(b) for b in e.grid_bounds]}"
            )
    _check_choice("preset", cfg.preset, PRESETS)
    _check_positive("qdrl.max_env_steps", cfg.qdrl.max_env_steps)
    _check_choice("runtime.backend", cfg.runtime.backend, BACKENDS)
    _check_positive("runtime.cpus", cfg.runtime.cpus, strict=False)
    _check_positive("runtime.max_worker_restarts", cfg.runtime.max_worker_restarts, strict=False)
    _check_positive("checkpoint.every", cfg.checkpoint.every, strict=False)
    _check_positive("tracking.flush_every_s", cfg.tracking.flush_every_s)
    # The workers share an iteration's chunks on Ray; in process one evaluator plays them all.
    if cfg.runtime.backend == "ray" and not 1 <= cfg.runtime.workers <= e.pairs // e.batch_pairs:
        raise ConfigError(
            f"runtime.workers: must be in 1..es.pairs / es.batch_pairs "
            f"({e.pairs // e.batch_pairs} chunks), got {cfg.runtime.workers}"
        )
    sizes = cfg.td3.actor_hidden
    if not sizes or any(s <= 0 for s in sizes):
        raise ConfigError(
            f"td3.actor_hidden: must be a non-empty list of positive sizes, got {sizes!r}"
        )


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parses ``key.sub=value``; the value is read as TOML (``3``, ``0.2``, ``true``, ``[64, 32]``),
    and taken as a bare string when it is not valid TOML (``variant=q-td3``)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value, e.g. --set td3.lr=1e-3")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: expected key=value, e.g. --set td3.lr=1e-3")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.split("."), value


def _set_nested(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(path)}: '{part}' is not a table")
        node = child
    node[path[-1]] = value


def preset_values(name: str) -> dict[str, Any]:
    """The dotted keys a preset sets and their values."""
    _check_choice("preset", name, PRESETS)
    return {key: value for key, (value, _) in PRESETS[name].items()}


def _with_preset(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a file with its overrides) over the values of the preset it names."""
    name = data.get("preset", "paper")
    if not isinstance(name, str):
        raise ConfigError(f"preset: expected a string, got {name!r}")
    layered: dict[str, Any] = {}
    for key, value in preset_values(name).items():
        _set_nested(layered, key.split("."), value)

    def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
        out = dict(base)
        for k, v in top.items():
            both = isinstance(v, dict) and isinstance(out.get(k), dict)
            out[k] = merge(out[k], v) if both else v
        return out

    return merge(layered, data)


def load_config_text(text: str) -> ExperimentConfig:
    """A config from TOML text (a checkpoint's copy of its run's config, which names every key
    of the qdray that wrote it). An ES run's that names no ``es.policy`` was written before the
    ME-ES code's ES was the default: it gets the values that run had
    (:data:`ES_BEFORE_ME_ES_CODE`), so that it resumes as it began."""
    data = tomllib.loads(text)
    es = data.get("es")
    if data.get("qdrl", {}).get("variant") in ES_VARIANTS and isinstance(es, dict):
        if "policy" not in es:
            from qdray.envs import ENVS  # local: the env registry imports gymnasium

            env = ENVS.get(data.get("env", {}).get("id", ""))
            # Its grid spanned the env's outcome bounds.
            grid = [list(b) for b in env.outcome_bounds] if env is not None else []
            data["es"] = {**ES_BEFORE_ME_ES_CODE, "grid_bounds": grid, **es}
    return validate(_build(ExperimentConfig, _with_preset(data)))


#: The sections a resumed run may change: where and how fast it runs, never what it computes.
RESUME_SECTIONS = ("runtime",)


def with_resume_overrides(
    cfg: ExperimentConfig, overrides: typing.Sequence[str]
) -> tuple[ExperimentConfig, list[str]]:
    """``cfg`` (a resumed run's) with ``key=value`` overrides of :data:`RESUME_SECTIONS` only
    (``runtime.torch_threads=1``, ``runtime.workers=15``), validated; and a ``key old -> new``
    line for each value that changed. Any other key raises :class:`ConfigError` before anything
    runs: a resumed run goes on computing what it began to."""
    data = to_dict(cfg)
    for text in overrides:
        key, value = parse_override(text)
        if key[0] not in RESUME_SECTIONS or len(key) != 2:
            raise ConfigError(
                f"--set {text!r}: a resumed run may change only "
                f"{', '.join(s + '.*' for s in RESUME_SECTIONS)} (where and how fast it runs); "
                f"{'.'.join(key)} would change what it computes: start a new run for that"
            )
        _set_nested(data, key, value)
    new = validate(_build(ExperimentConfig, data))
    before, after = flatten(to_dict(cfg)), flatten(to_dict(new))
    changed = [
        f"{key} {toml_value(before[key])} -> {toml_value(value)}"
        for key, value in after.items()
        if value != before[key]
    ]
    return new, changed


def load_config(
    path: str | Path | None = None,
    overrides: typing.Sequence[str] = (),
    **top_level: Any,
) -> ExperimentConfig:
    """Reads a TOML config, applies ``key=value`` overrides, then validates.

    Args:
        path: a TOML file; None starts from the defaults.
        overrides: ``key.sub=value`` strings, applied in order after the file.
        **top_level: more overrides as dotted keys with ``__`` for dots (``qdrl__max_env_steps``),
            applied last; None values are skipped (unset command-line flags).
    """
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path}: not valid TOML: {err}") from None
    for text in overrides:
        key, value = parse_override(text)
        _set_nested(data, key, value)
    for name, value in top_level.items():
        if value is not None:
            _set_nested(data, name.split("__"), value)
    return validate(_build(ExperimentConfig, _with_preset(data)))


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as nested plain values (tuples as lists), ready for TOML or JSON."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"td3": {"lr": 1e-3}}`` -> ``{"td3.lr": 1e-3}``."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def toml_value(v: Any) -> str:
    """One value as a TOML literal (what ``--set key=VALUE`` and config files read)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def to_toml(cfg: ExperimentConfig) -> str:
    """Writes the config back as TOML (top-level keys first, then one table per component)."""
    fmt = toml_value
    data = to_dict(cfg)
    lines = [f"{k} = {fmt(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines.extend(f"{kk} = {fmt(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"


def describe_keys() -> list[tuple[str, str, str]]:
    """(key, default, help) for every config key, for ``qdray keys``; a key that a preset sets
    says so at the end of its help, with the value from :data:`PRESETS`."""
    rows: list[tuple[str, str, str]] = []

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, prefix + f.name + ".")
            else:
                default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                key, text = prefix + f.name, f.metadata.get("help", "")
                text += "".join(
                    f" [the {name} preset: {keys[key][0]!r}]"
                    for name, keys in PRESETS.items()
                    if key in keys
                )
                rows.append((key, repr(default), text))

    walk(ExperimentConfig, "")
    return rows
